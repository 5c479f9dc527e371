"""HiP3: Hierarchical Pareto Policy Pool (Algorithm 1), offline pool building and online bandit fine-tuning."""

import contextlib
import dataclasses
import io
import json
import os
import pickle
import tempfile
import zipfile
from collections.abc import Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Executor, wait
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
import pandas as pd
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.utils import get_device
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv
from tqdm.auto import tqdm

from sb3_hip3.common.bandits import DEPLOY_CHOICES, BaseBandit, PolicyExpansionBandit, make_bandit
from sb3_hip3.common.evaluation import SWITCH_STEPS, EvaluationCallback, evaluation_seed
from sb3_hip3.common.families import env_family
from sb3_hip3.common.io import atomic_path, write_text_atomically
from sb3_hip3.common.parallel import check_executor, process_executor, ray_executor
from sb3_hip3.common.pareto import neighbour_vectors, reference_vectors
from sb3_hip3.common.temperature import checked_temperature_learning_rate
from sb3_hip3.data import OfflineDataset, load_dataset
from sb3_hip3.dynamics.dyna import INITIAL_ROLLOUT_STATES, DynaCallback, MixedReplayBuffer
from sb3_hip3.dynamics.ensemble import ProbabilisticEnsemble, copy_ensemble
from sb3_hip3.hip3.finetune import HierarchicalSAC, UtilityFn, held_choice_returns
from sb3_hip3.hip3.fqe import fitted_q_evaluation
from sb3_hip3.hip3.offline import (
    ReferenceVectorJob,
    finished_start,
    job_to_dict,
    read_progress,
    run_reference_vector_job,
    run_reference_vector_jobs_in_lockstep,
    same_job,
)
from sb3_hip3.hip3.pool import ParetoPool, PoolEntry
from sb3_hip3.hip3.scale import dataset_mean_returns, dataset_objective_scale
from sb3_hip3.mosaic import MOSAIC
from sb3_hip3.mosaic.objectives import ObjectiveScale

#: Table 6(a) offline model-rollout length per env family.
OFFLINE_ROLLOUT_LENGTHS = {"hopper": 5, "halfcheetah": 3, "walker2d": 1}
TOPK_METHODS = ("online", "pareto", "model", "fqe")
#: What the arms maximize online (see HiP3's ``online_objective``).
ONLINE_OBJECTIVES = ("tradeoff", "tradeoff_start", "reward")
#: How the offline stage trains its reference vectors (see ``HiP3``'s pool_trainer).
POOL_TRAINERS = ("process", "batched")
#: Where each reference vector's critics start (see ``HiP3``'s critic_init).
CRITIC_INITS = ("zero", "data")
#: HiP3's constructor arguments that only :meth:`HiP3.finetune` reads (Alg. 1 lines 13-27: top-K, bandit, online Dyna
#: and SAC, the evaluations): two HiP3s that differ in these build the same pool. Next to the constructor, so that a new
#: argument is placed here or not where it is added.
ONLINE_ARGUMENTS = frozenset(
    (
        "n_online_policies",
        "topk_method",
        "topk_rollouts",
        "topk_horizon",
        "topk_finalists",
        "topk_finalist_episodes",
        "fqe_kwargs",
        "bandit",
        "bandit_kwargs",
        "model_train_freq",
        "model_retain_epochs",
        "online_rollout_length",
        "online_rollout_batch_size",
        "real_ratio",
        "gradient_steps",
        "ent_coef",
        "online_objective",
        "uncertainty_brake",
        "anchor_coef",
        "behaviour_anchor",
        "conservative_coef",
        "anchor_steps",
        "keep_pool_policies",
        "bandit_horizon",
        "warm_start_bandit",
        "deployment_test_every",
        "deployment_window",
        "deployment_choice",
        "eval_freq",
        "n_eval_episodes",
    )
)
#: One real step as SB3's ``ReplayBuffer.add`` takes it: obs, next_obs, action, reward, done, infos.
Transition = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]
#: The real episodes one policy played in the top-K selection, in order, each its transitions.
Episodes = list[list[Transition]]
FORMAT = "sb3_hip3.HiP3/2"


def _is_auto_with_value(ent_coef: str) -> bool:
    """Whether ``ent_coef`` is SB3's ``"auto_<x>"`` with a positive number x."""
    try:
        return ent_coef.startswith("auto_") and float(ent_coef[len("auto_") :]) > 0
    except ValueError:
        return False


def _check_online_departures(
    anchor_coef: float,
    anchor_steps: int | None,
    behaviour_anchor: float,
    uncertainty_brake: float,
    conservative_coef: float,
    bandit_horizon: int,
    deployment_test_every: int,
    deployment_window: int,
) -> None:
    """A clear error for each online setting outside its range (HiP3's arguments of the same names)."""
    if not 0.0 <= anchor_coef <= 1.0:
        raise ValueError(f"anchor_coef is a fraction of the way back to the pool policy, in [0, 1]: got {anchor_coef}")
    if anchor_steps is not None and anchor_steps <= 0:
        raise ValueError(f"anchor_steps must be positive (or None: a constant anchor), got {anchor_steps}")
    if behaviour_anchor < 0:
        raise ValueError(f"behaviour_anchor is a weight on the squared action distance, >= 0: got {behaviour_anchor}")
    if uncertainty_brake < 0:
        raise ValueError(f"uncertainty_brake is a weight on u_hat, >= 0: got {uncertainty_brake}")
    if conservative_coef < 0:
        raise ValueError(f"conservative_coef is the weight of CQL's penalty, >= 0: got {conservative_coef}")
    if bandit_horizon < 1:
        raise ValueError(f"bandit_horizon counts real steps, >= 1: got {bandit_horizon}")
    counts = (("deployment_test_every", deployment_test_every, 0), ("deployment_window", deployment_window, 1))
    for name, value, least in counts:
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < least:
            raise ValueError(f"{name} counts real episodes, an integer >= {least}: got {value!r}")


def _time_limit(venv: DummyVecEnv) -> int | None:
    """The online env's episode limit in steps (its ``TimeLimit``), None where it has none."""
    spec = venv.envs[0].spec
    return None if spec is None or spec.max_episode_steps is None else int(spec.max_episode_steps)


def _check_topk_finalists(topk_method: str, finalists: int, finalist_episodes: int) -> None:
    """A clear error for a second selection stage (HiP3's ``topk_finalists``) out of range or without real rollouts."""
    for name, value, least in (("topk_finalists", finalists, 0), ("topk_finalist_episodes", finalist_episodes, 1)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < least:
            raise ValueError(f"{name} counts {name.split('_')[-1]}, an integer >= {least}: got {value!r}")
    if finalists and topk_method != "online":
        raise ValueError("topk_finalists is a second stage of the real rollouts' selection: needs topk_method='online'")


def _check_pool_training(
    bc_steps: int, shared_start_blocks: int, snapshot_averaging: float, pool_trainer: str, critic_init: str
) -> None:
    """A clear error for each setting of how the reference vectors train that is out of range or cannot combine."""
    if isinstance(shared_start_blocks, bool) or not isinstance(shared_start_blocks, int) or shared_start_blocks < 0:
        raise ValueError(f"shared_start_blocks counts the shared start's blocks, an integer >= 0: got {shared_start_blocks!r}")
    if critic_init not in CRITIC_INITS:
        raise ValueError(f"critic_init must be one of {CRITIC_INITS}, got {critic_init!r}")
    if bc_steps < 0:
        raise ValueError(f"bc_steps counts behaviour-cloning steps, >= 0: got {bc_steps}")
    if pool_trainer not in POOL_TRAINERS:
        raise ValueError(f"pool_trainer must be one of {POOL_TRAINERS}, got {pool_trainer!r}")
    if not 0.0 <= snapshot_averaging <= 1.0:
        raise ValueError(f"snapshot_averaging is the average's rate per actor step, in [0, 1]: got {snapshot_averaging}")
    if snapshot_averaging > 0 and pool_trainer == "batched":
        raise ValueError("snapshot_averaging follows each vector's own actor steps: use pool_trainer='process'")


class HiP3:
    """
    Hierarchical Pareto Policy Pool (HiP3, Algorithm 1).

    Offline (:meth:`learn_offline`, lines 3-13): fit the ensemble on the dataset, train one MOSAIC policy per reference
    vector of Eq. 3 on the model env, run the neighbourhood search around each, and keep the top ``n_offline_policies``
    snapshots by non-dominated sorting of their (J_r, J_u) measured by model rollouts. The reference vectors are
    independent jobs that run in parallel processes (one torch thread each); every snapshot is on disk as soon as it
    is taken and an interrupted run resumes where it stopped. The offline stage never touches the real env.

    Online (:meth:`finetune`, lines 14-27): pick the top ``n_online_policies`` (by short real rollouts, counted in the
    budget; or, with no real step, from the pool's own objectives or by Fitted Q Evaluation on the dataset, computed
    offline), then at every real step a contextual bandit picks the acting policy, which alone is updated by SAC on
    batches from D_E and D_M; every ``model_train_freq`` steps the ensemble is retrained on D_E and k-step model
    rollouts, acted by the bandit's choice of policy per state, refill D_M. The offline dataset is not used online.

    Algorithm 1 line 5 lets D_M accumulate across the reference vectors; here each job keeps its own model-rollout
    buffer, which is what makes the jobs independent and parallel.

    Step units: a *block* is ``block_steps`` steps of the model VecEnv, each stepping ``offline_rollout_batch_size``
    rollouts and doing one MOSAIC gradient step, so the offline stage does
    ``n_reference_vectors * (n_global_blocks + 2 n_local_blocks) * block_steps`` gradient steps (Table 6: 5 x (180K + 2
    x 10K) = 1M). Online, one step is one real env step followed by ``gradient_steps`` SAC updates.

    :param env_id: gymnasium id of the task the data comes from (termination function, scores, spaces).
    :param run_dir: folder for the offline artifacts (model, jobs, snapshots, pool) and logs; if None, a temporary
        folder made at the first write (a HiP3 only built or loaded leaves none). Reusing a folder resumes the run it
        holds.
    :param n_jobs: processes for the reference-vector jobs (default: one per reference vector, at most the cores);
        1 runs them in this process; with ``pool_trainer="batched"``, the number of lockstep groups. With
        ``executor="ray"``: the CPUs of the local Ray instance started when this process is not connected to Ray yet.
    :param executor: where the reference-vector jobs run: ``"process"``, local spawn processes; ``"ray"``, Ray tasks
        (a job or a lockstep group each) of one CPU each, and a 1 / tasks GPU share on CUDA, on the Ray this process
        is connected to, else the cluster ``RAY_ADDRESS`` names, else a local instance; the run folder must be one
        every node sees.
        The pool is the same either way for the same seed.
    :param kappa: temperature of ``u_hat = exp(-u / kappa)``; ``"auto"`` (default) sets it after the model fit so that
        the median u_hat on the dataset is 0.5 (:func:`~sb3_hip3.common.uncertainty.auto_kappa`), whatever the
        env's units of u.
    :param tau: the target networks' Polyak coefficient, online (and offline unless ``offline_tau`` is given).
    :param offline_tau: MOSAIC's Polyak coefficient; a preset that scales the offline budget down scales it up by
        the same factor, so that the critics get the paper's number of target-network time constants before the
        switch (``None``: ``tau``).
    :param offline_ent_coef_learning_rate: MOSAIC's temperature learning rate (its ``ent_coef_learning_rate``). In
        N updates Adam takes alpha at most ``exp(-N lr)`` below its start, so a preset that cuts the updates per
        vector raises it to keep the temperature's reach; ``None``: ``learning_rate``. MOSAIC alone: its alpha is
        capped (``max_ent_coef``) and its critics' targets carry no entropy bonus. Another offline learner (the LS
        pool's SB3 SACs) keeps SAC's rate, as it takes none of MOSAIC's own settings.
    :param ent_coef: the online SAC temperature, always tuned: ``"auto"`` starts each policy at its offline MOSAIC
        alpha (in reward units), ``"auto_<x>"`` at x.
    :param max_ent_coef: Table 6's "Max SAC alpha": upper bound on the tuned temperature, offline (MOSAIC, in its
        normalized-reward units) and online; ``None``: unbounded.
    :param online_objective: what each arm's SAC maximizes online. ``"reward"``: the real reward, Alg. 1 line 27 as
        written. ``"tradeoff"``: the arm keeps its reference vector's trade-off, ``r + w u_hat`` with ``w`` from v and
        the objective scale (:meth:`MOSAIC.utility_weight`), its critic ``Q_r + w Q_u`` starting from both offline
        critics; u_hat is the online model's, so the pessimism fades where the model is retrained on real data. An
        option, not the default, until the benchmark's ``online`` ablation decides it over seeds
        (``benchmarks/results/switch``: on one pool, the first updates lose the pool policies either way).
        ``"tradeoff_start"``: the critic starts as ``Q_r + w Q_u`` and learns the real reward alone, so the
        pessimism it starts with fades through the bootstrap as MOPO's uncertainty penalty does when MBPO fine-tunes
        MOPO's critic on the reward (measured: MOPO's policy with a fresh critic stops learning online,
        ``benchmarks/results/online_swap-midi-medium-replay.md``).
    :param uncertainty_brake: c >= 0: each arm's online actor climbs ``Q + c u_hat(s, a)``, u_hat of the online
        (retrained) model, its critic unchanged (:class:`~sb3_hip3.hip3.finetune.UncertaintyBrake`); c in return
        units per unit of u_hat. 0 (Alg. 1): none. Not in the paper: at the switch both offline critics rank the
        saturated corners of the action box above the pool policies' actions, where the model's one-step u_hat is
        about half as high (``benchmarks/results/switch/action-gradient.md``). Measured at c = 10 and 50
        (``bench_switch.py`` variants ``brake<c>``): the actions stay smaller and the pool policies still fall
        within 25 steps, so an option, not the default.
    :param anchor_coef: after each online update the trained arm's actor weights move this fraction of the way back
        to the pool policy's (decaying to 0 over ``anchor_steps`` real steps; ``None``: constant); 0 (Alg. 1): none.
        Not in the paper: it holds a pool policy through SAC's first steps, which otherwise lose it
        (``benchmarks/results/switch``).
    :param behaviour_anchor: beta >= 0: each arm's online actor climbs ``Q - beta mean|Q| |a - mu_0(s)|^2``, mu_0
        its pool policy's action (TD3+BC's regularizer and scale, :class:`~sb3_hip3.hip3.finetune.BehaviourAnchor`;
        TD3+BC's alpha = 2.5 is beta = 0.4), decaying to 0 over ``anchor_steps``; 0 (Alg. 1): none. Not in the paper:
        the pull on the pool policy's behaviour rather than on its weights (``anchor_coef``).
    :param conservative_coef: c >= 0: each arm's online critic loss gets CQL(H)'s penalty with weight c (Kumar et
        al., 2020; :class:`~sb3_hip3.hip3.finetune.ConservativePenalty`), decaying to 0 over ``anchor_steps``; 0
        (Alg. 1): plain SAC. Not in the paper: at the switch D_E and D_M hold only the pool policies' actions and the
        plain critics extrapolate off them to the action box's corners, which the actors climb and fall
        (``benchmarks/results/switch``).
    :param anchor_steps: the anchors and the conservative penalty fall linearly to 0 over this many real steps after
        the switch; ``None``: constant.
    :param keep_pool_policies: every top-K policy is also kept as it was at the switch, never trained, next to its
        fine-tuned copy (2K arms: arm k the pool's policy, arm K + k its copy): policy expansion (PEX; Zhang et al.,
        2023), not in the paper; needs ``warm_start_bandit``. Fine-tuning acts and trains with the copies as Alg. 1
        does with its arms, and :meth:`predict` deploys each policy as kept until its copy's recent real episodes
        earned more than the kept policy's top-K selection rollouts, both on the measure that ranked the top K
        (:meth:`deployment_horizon`: the first ``topk_horizon`` steps, or whole episodes with ``topk_finalists``;
        :class:`~sb3_hip3.common.bandits.PolicyExpansionBandit`); a kept policy acts with its deterministic action,
        as the pool scored it. ``False`` (Alg. 1): K arms, deployed as fine-tuned.
    :param deployment_test_every: with ``keep_pool_policies``, n >= 1: a copy's episode returns are measured on every
        n-th real episode only, a deployment test in which the copy that begins it acts alone and deterministically for
        its first :meth:`deployment_horizon` steps (within the budget, stored and trained on as any step), so that it is
        compared with its kept policy on like returns (:class:`~sb3_hip3.hip3.finetune.EpisodeStart`); 0: on every
        episode, as it explored. Not in the paper.
    :param deployment_window: each side's last this many episode returns are what deployment compares
        (:class:`~sb3_hip3.common.bandits.PolicyExpansionBandit`'s window).
    :param deployment_choice: with ``keep_pool_policies``, which policy :meth:`predict` acts with: ``"bandit"``, the
        bandit's choice per state (Alg. 1); ``"returns"``, in every state the one policy whose deployed side (kept or
        copy) has the highest recent mean episode return, the kept side's being its top-K selection rollouts on the
        measure that ranked them (:meth:`deployment_horizon`;
        :meth:`~sb3_hip3.common.bandits.PolicyExpansionBandit.best_policy`). Fine-tuning follows the bandit either
        way. Not in the paper: only the copies act online, so the bandit learns its choice between kept policies from
        what their copies earn.
    :param bandit_horizon: H >= 1: the bandit chooses every H real steps (and at each episode's start), its choice
        acts for those steps and is rewarded with their discounted return
        (:class:`~sb3_hip3.hip3.finetune.HeldChoice`; :meth:`predict` holds it too); 1 (Alg. 1 lines 23 and 25): a
        choice per step, rewarded with the step's own reward, which on a terminating task rates a policy that speeds
        up before it falls above one that stays up. Not in the paper.
    :param topk_finalists: F: with ``topk_method="online"``, a second stage of the selection: the F best by their
        rollouts cut at ``topk_horizon`` each play ``topk_finalist_episodes`` more real episodes, whole (to their end
        or the env's time limit, counted in the budget and stored in D_E as the first stage's), and the top K are the
        finalists with the best mean return over those; 0 (default, Alg. 1 line 15): one stage. An F below K counts
        as K, so that the second stage ranks every policy it selects (an ablation over K keeps one F). Not in the
        paper: one rollout cut at ``topk_horizon`` ranks a policy that earns fast and falls above one that stands,
        and one episode is noisy (``benchmarks/results/midi/FINDINGS.md``, ``benchmarks/results/topk*``).
    :param topk_finalist_episodes: R >= 1, the whole episodes each finalist plays.
    :param warm_start_bandit: the bandit's first observations are the top-K selection's real rollouts (``topk_method
        ="online"``), each cut into the choices the bandit would hold and credited to its policy's arm (the kept one
        with ``keep_pool_policies``, whose deterministic actions they are): the bandit starts knowing what each policy
        earned, instead of rating an untried arm at 0 and the first arm it tried at whatever that earned, which with
        returns as rewards no confidence bonus outweighs. ``False`` (Alg. 1 line 16): a fresh bandit. Not in the
        paper.
    :param bc_steps: Algorithm 1 line 6, "Initialize a policy", which the paper leaves open: 0 keeps SB3's
        initialization; n > 0 starts every reference vector's policy from n steps of behaviour cloning on the
        dataset (least squares on the mean action, :func:`~sb3_hip3.common.behaviour_cloning.behaviour_clone`; P3
        starts its policies from behaviour cloning too), on top of the offline budget. With ``shared_start_blocks``
        the shared start is the policy cloned.
    :param shared_start_blocks: line 6 again: 0 starts each reference vector's policy anew; n > 0 first trains one
        MOSAIC policy ``n`` blocks toward the middle vector ``((tau_a + tau_b) / 2, (tau_a + tau_b) / 2)`` (in
        ``<run_dir>/offline/start``, resumable as a vector's job) and starts every vector's policy from it: its
        weights, critics, temperature and optimizer states, a fresh replay buffer, the vector's own seed. Each pool
        policy's lineage is then ``n + n_global_blocks + 2 n_local_blocks`` blocks long, and the offline stage trains
        ``n + n_reference_vectors (n_global_blocks + 2 n_local_blocks)`` blocks (to keep a budget, take ``n /
        n_reference_vectors`` from ``n_global_blocks``, as the benchmark's ``start`` ablation does). Not in the paper:
        at ``midi`` the offline updates one policy receives decide whether its fine-tuned copy climbs online, and 5
        vectors give each a fifth of them (``benchmarks/results/midi-ablation-pool/FINDINGS.md``).
    :param snapshot_averaging: rate in [0, 1] of a Polyak average of each reference vector's actor weights, updated
        after every actor step, that its snapshots hold (and are scored with) in place of the last weights, training
        going on from the last ones (:class:`~sb3_hip3.hip3.offline.ActorAverage`); 0 (Alg. 1 line 12): the last
        weights. Not in the paper: one vector's snapshots a block apart differ in real return about as much as the
        whole pool (``benchmarks/results/pool_noise.md``). Needs ``pool_trainer="process"``.
    :param pool_trainer: how the reference-vector jobs train: ``"process"``, each MOSAIC alone (in its own process
        with ``n_jobs > 1``, or as a Ray task); ``"batched"``, in ``n_jobs`` lockstep groups (vector i in group
        ``i mod n_jobs``), each group one batched network (:class:`~sb3_hip3.mosaic.lockstep.LockstepMOSAIC`) in a
        process of its own (or a Ray task; with ``n_jobs=1`` this process), one torch thread each, its vectors'
        model rollouts stepping through the one world model together
        (:func:`~sb3_hip3.dynamics.model_env.step_model_envs`): each vector keeps its own env, buffer, stage,
        temperature and optimizer state, and its snapshots are the same MOSAIC zips. Groups in processes rather than
        one group on several threads: the small batched products of these networks do not spread over threads
        (``benchmarks/results/pool.md``).
        The same algorithm either way, not the same random draws (so not the same pool bit for bit).
    :param critic_init: where each reference vector's critics start: ``"zero"`` (Alg. 2, SB3's initialization:
        outputs about 0) or ``"data"``, at the data's mean discounted returns ``(H mean r, H mean u_hat)`` over the
        objective scale's dataset sample (MOSAIC's ``initial_q``; :func:`~sb3_hip3.hip3.scale.dataset_mean_returns`).
        Not in the paper: the critics converge in about ``1 / (offline_tau (1 - gamma))`` updates, 5,000 in ``mini``
        (4,000 per vector), and until then the stage logic reads ``Q = 0`` wherever the data's signals put it (mini
        HalfCheetah random: ``J = (0.65, -0.64)``, every vector correcting toward J_u throughout;
        ``benchmarks/results/critic_start.md``).
    The other parameters are named as in ``hyperparams/hip3.yml`` and Table 6.
    """

    #: The SB3 class of the pool's policies.
    pool_algorithm: type[SAC] = MOSAIC

    def __init__(
        self,
        env_id: str,
        n_reference_vectors: int = 5,
        tau_a: float = 0.1,
        tau_b: float = 0.9,
        epsilon: float = 0.05,
        n_global_blocks: int = 180,
        n_local_blocks: int = 10,
        block_steps: int = 1000,
        n_offline_policies: int = 100,
        n_online_policies: int = 5,
        offline_rollout_length: int | None = None,
        offline_rollout_batch_size: int = 50,
        kappa: float | str = "auto",
        constraint_threshold: float | None = None,
        n_model_eval_rollouts: int = 10,
        model_eval_horizon: int = 100,
        policy_kwargs: dict[str, Any] | None = None,
        mosaic_kwargs: dict[str, Any] | None = None,
        ensemble_kwargs: dict[str, Any] | None = None,
        model_fit_kwargs: dict[str, Any] | None = None,
        topk_method: str = "online",
        topk_rollouts: int = 1,
        topk_horizon: int = 100,
        topk_finalists: int = 0,
        topk_finalist_episodes: int = 2,
        fqe_kwargs: dict[str, Any] | None = None,
        bandit: str = "linucb",
        bandit_kwargs: dict[str, Any] | None = None,
        model_train_freq: int = 500,
        model_retain_epochs: int = 5,
        online_rollout_length: int = 1,
        online_rollout_batch_size: int = 50_000,
        real_ratio: float = 0.05,
        learning_rate: float = 3e-4,
        batch_size: int = 256,
        gamma: float = 0.99,
        tau: float = 0.005,
        offline_tau: float | None = None,
        offline_ent_coef_learning_rate: float | None = None,
        gradient_steps: int = 15,
        ent_coef: str = "auto",
        max_ent_coef: float | None = 1.0,
        online_objective: str = "reward",
        uncertainty_brake: float = 0.0,
        anchor_coef: float = 0.0,
        behaviour_anchor: float = 0.0,
        conservative_coef: float = 0.0,
        anchor_steps: int | None = None,
        keep_pool_policies: bool = False,
        bandit_horizon: int = 1,
        warm_start_bandit: bool = False,
        deployment_test_every: int = 0,
        deployment_window: int = 10,
        deployment_choice: str = "bandit",
        bc_steps: int = 0,
        shared_start_blocks: int = 0,
        snapshot_averaging: float = 0.0,
        pool_trainer: str = "process",
        critic_init: str = "zero",
        eval_freq: int = 1000,
        n_eval_episodes: int = 10,
        run_dir: str | None = None,
        n_jobs: int | None = None,
        executor: str = "process",
        log_formats: Sequence[str] = ("csv",),
        seed: int | None = None,
        device: str = "auto",
        verbose: int = 1,
    ) -> None:
        if env_id not in gym.registry:
            raise ValueError(f"Unknown env id {env_id!r}: register it with gymnasium (or `import sb3_hip3` for the novel ids)")
        if topk_method not in TOPK_METHODS:
            raise ValueError(f"topk_method must be one of {TOPK_METHODS}, got {topk_method!r}")
        if not (isinstance(ent_coef, str) and (ent_coef == "auto" or _is_auto_with_value(ent_coef))):
            raise ValueError(
                f"ent_coef must be 'auto' or 'auto_<positive initial value>' (alpha is tuned online), got {ent_coef!r}"
            )
        reference_vectors(n_reference_vectors, tau_a, tau_b)  # bad tau_a / tau_b fail here, not after the model fit
        if not (kappa == "auto" or (isinstance(kappa, (int, float)) and kappa > 0)):
            raise ValueError(f"kappa must be 'auto' or a positive number, got {kappa!r}")
        _check_online_departures(
            anchor_coef,
            anchor_steps,
            behaviour_anchor,
            uncertainty_brake,
            conservative_coef,
            bandit_horizon,
            deployment_test_every,
            deployment_window,
        )
        _check_topk_finalists(topk_method, topk_finalists, topk_finalist_episodes)
        if warm_start_bandit and topk_method != "online":
            raise ValueError("warm_start_bandit learns from the top-K selection's real rollouts: needs topk_method='online'")
        if keep_pool_policies and not warm_start_bandit:
            raise ValueError("keep_pool_policies judges a kept policy by its top-K rollouts: needs warm_start_bandit")
        if deployment_test_every and not keep_pool_policies:
            raise ValueError("deployment_test_every tests a copy against its kept pool policy: needs keep_pool_policies")
        if deployment_choice not in DEPLOY_CHOICES:
            raise ValueError(f"deployment_choice must be one of {DEPLOY_CHOICES}, got {deployment_choice!r}")
        if deployment_choice != "bandit" and not keep_pool_policies:
            raise ValueError(f"deployment_choice={deployment_choice!r} ranks kept pool policies: needs keep_pool_policies")
        check_executor(executor)
        _check_pool_training(bc_steps, shared_start_blocks, snapshot_averaging, pool_trainer, critic_init)
        if online_objective not in ONLINE_OBJECTIVES:
            raise ValueError(f"online_objective must be one of {ONLINE_OBJECTIVES}, got {online_objective!r}")
        if n_online_policies > n_offline_policies:
            raise ValueError(f"n_online_policies ({n_online_policies}) exceeds n_offline_policies ({n_offline_policies})")
        self.config = {key: value for key, value in locals().items() if key not in ("self", "__class__")}
        self.env_id = env_id
        self.n_reference_vectors = n_reference_vectors
        self.tau_a, self.tau_b, self.epsilon = tau_a, tau_b, epsilon
        self.n_global_blocks, self.n_local_blocks, self.block_steps = n_global_blocks, n_local_blocks, block_steps
        self.n_offline_policies, self.n_online_policies = n_offline_policies, n_online_policies
        self.offline_rollout_length = offline_rollout_length or OFFLINE_ROLLOUT_LENGTHS.get(env_family(env_id), 1)
        self.offline_rollout_batch_size = offline_rollout_batch_size
        self.kappa, self.constraint_threshold = kappa, constraint_threshold
        self.n_model_eval_rollouts, self.model_eval_horizon = n_model_eval_rollouts, model_eval_horizon
        self.policy_kwargs = dict(policy_kwargs or {"net_arch": [256, 256]})
        self.mosaic_kwargs = dict(mosaic_kwargs or {})
        self.ensemble_kwargs = dict(ensemble_kwargs or {})
        self.model_fit_kwargs = dict(model_fit_kwargs or {})
        self.topk_method, self.topk_rollouts, self.topk_horizon = topk_method, topk_rollouts, topk_horizon
        self.topk_finalists, self.topk_finalist_episodes = topk_finalists, topk_finalist_episodes
        self.fqe_kwargs = dict(fqe_kwargs or {})
        self.bandit_name, self.bandit_kwargs = bandit, dict(bandit_kwargs or {})
        make_bandit(bandit, 1, 0, **self.bandit_kwargs)  # a wrong name or argument fails here, not after the offline stage
        self.model_train_freq, self.model_retain_epochs = model_train_freq, model_retain_epochs
        self.online_rollout_length, self.online_rollout_batch_size = online_rollout_length, online_rollout_batch_size
        self.real_ratio = real_ratio
        self.learning_rate, self.batch_size, self.gamma, self.tau = learning_rate, batch_size, gamma, tau
        self.offline_tau = tau if offline_tau is None else offline_tau
        self.offline_ent_coef_learning_rate = checked_temperature_learning_rate(
            offline_ent_coef_learning_rate, "offline_ent_coef_learning_rate"
        )
        self.gradient_steps, self.ent_coef, self.max_ent_coef = gradient_steps, ent_coef, max_ent_coef
        self.online_objective = online_objective
        self.uncertainty_brake = uncertainty_brake
        self.anchor_coef, self.behaviour_anchor, self.anchor_steps = anchor_coef, behaviour_anchor, anchor_steps
        self.conservative_coef = conservative_coef
        self.keep_pool_policies, self.bandit_horizon = keep_pool_policies, bandit_horizon
        self.warm_start_bandit = warm_start_bandit
        self.deployment_test_every, self.deployment_window = deployment_test_every, deployment_window
        self.deployment_choice = deployment_choice
        self.bc_steps = bc_steps
        self.shared_start_blocks = shared_start_blocks
        self.snapshot_averaging = snapshot_averaging
        self.pool_trainer = pool_trainer
        self.critic_init = critic_init
        self.eval_freq, self.n_eval_episodes = eval_freq, n_eval_episodes
        self._run_dir = run_dir
        self.n_jobs = n_jobs or max(1, min(n_reference_vectors, len(os.sched_getaffinity(0))))
        self.executor = executor
        self.log_formats = tuple(log_formats)
        self.seed = seed
        self.device = device
        self.verbose = verbose

        reference_env = gym.make(env_id)
        observation_space, action_space = reference_env.observation_space, reference_env.action_space
        reference_env.close()
        if not (isinstance(observation_space, spaces.Box) and isinstance(action_space, spaces.Box)):
            raise ValueError(f"HiP3 needs Box observation and action spaces; {env_id} has {observation_space}, {action_space}")
        self.observation_space: spaces.Box = observation_space
        self.action_space: spaces.Box = action_space
        self.ensemble: ProbabilisticEnsemble | None = None
        self.pool: ParetoPool | None = None
        self.kappa_value: float | None = None
        self.objective_scale: ObjectiveScale | None = None
        self.arm_models: list[Any] = []
        self.bandit: BaseBandit | None = None
        self.evaluations: list[dict[str, float]] = []
        self.bandit_probabilities = np.zeros((0, 0))
        #: Gradient updates each online policy received in the last :meth:`finetune`.
        self.arm_updates = np.zeros(0, dtype=np.int64)
        #: States :meth:`predict` has acted in, per arm (which policy deployment used: a kept one or its copy).
        self.predicted_arm_steps = np.zeros(0, dtype=np.int64)
        self.topk_steps = 0
        self._tie_breaker = np.random.default_rng(seed)

    @property
    def run_dir(self) -> str:
        """The run folder; without one given, a temporary folder made when something is first written there."""
        if self._run_dir is None:
            self._run_dir = tempfile.mkdtemp(prefix="hip3-")
        return self._run_dir

    # ================================================================== offline: Algorithm 1, lines 3-13

    def learn_offline(self, dataset: OfflineDataset | str | os.PathLike, progress_bar: bool = False) -> "HiP3":
        """
        Build the Pareto policy pool from an offline dataset (the real env is never stepped).

        :param dataset: an :class:`OfflineDataset` or a path :func:`~sb3_hip3.data.load_dataset` reads.
        :raises ValueError: if the dataset's spaces do not match ``env_id``'s.
        """
        dataset = self._check_dataset(dataset)
        self._fit_model(dataset)
        assert self.ensemble is not None
        self.kappa_value, self.objective_scale = dataset_objective_scale(
            self.ensemble, dataset, self.gamma, self.kappa, self.seed
        )
        vectors = reference_vectors(self.n_reference_vectors, self.tau_a, self.tau_b)
        start_path = None
        if self.shared_start_blocks > 0:
            start = self._shared_start_job(dataset)
            self._run_jobs([start], progress_bar, desc="shared start blocks", alone=True)
            start_path = finished_start(start)
        jobs = self._offline_jobs(vectors, dataset, start_path)
        records = self._run_jobs(jobs, progress_bar)
        self.pool = self._select_offline_policies(records)
        if self.topk_method == "fqe":
            self._score_pool_by_fqe(dataset)
        self.pool.save(os.path.join(self.run_dir, "pool.zip"))
        self._log_pool_metrics()
        return self

    def _score_pool_by_fqe(self, dataset: OfflineDataset) -> None:
        """For ``topk_method="fqe"``: each pool policy's value by Fitted Q Evaluation on the dataset (Table 10)."""
        assert self.pool is not None
        for entry in self.pool:
            if "fqe" not in entry.info:
                model = self.pool_algorithm.load(io.BytesIO(entry.model_bytes), device=self.device)
                kwargs = {"gamma": self.gamma, "seed": self.seed, **self.fqe_kwargs}
                entry.info["fqe"] = fitted_q_evaluation(model, dataset, **kwargs)

    def normalized_pool_objectives(self) -> np.ndarray:
        """
        The pool's (J_r, J_u) in MOSAIC's normalized objective space, where the reference vectors live.

        The model-rollout sums over ``model_eval_horizon`` steps become per-step means, mapped by the objective scale
        every MOSAIC learner of the pool used: ``(J_k / h - lo_k) / (hi_k - lo_k)``, so 0 and 1 are the dataset's 5%
        and 95% quantiles of r_hat and u_hat per step.

        :return: (n, 2) array.
        """
        assert self.pool is not None and self.objective_scale is not None
        per_step = self.pool.objectives / self.model_eval_horizon
        return np.stack(self.objective_scale.normalize_per_step(per_step[:, 0], per_step[:, 1]), axis=1)

    def _log_pool_metrics(self) -> None:
        """
        The pool's hypervolume, EUM and cardinality under MORL-Baselines' keys, in ``<run_dir>/offline``: measured in
        the normalized objective space (0 and 1 at the dataset's per-step quantiles) with the reference point
        (0, 0), so that pools of different runs and datasets compare.
        """
        assert self.pool is not None
        logger = configure(
            os.path.join(self.run_dir, "offline"), ["stdout", *self.log_formats] if self.verbose else list(self.log_formats)
        )
        for key, value in self.pool.metrics(reference_point=(0.0, 0.0), objectives=self.normalized_pool_objectives()).items():
            logger.record(f"eval/{key}", value)
        logger.record("eval/pool_size", len(self.pool))
        logger.dump(0)
        logger.close()

    def _check_dataset(self, dataset: OfflineDataset | str | os.PathLike) -> OfflineDataset:
        if not isinstance(dataset, OfflineDataset):
            dataset = load_dataset(dataset)
        try:
            dataset.check_spaces(self.observation_space, self.action_space)
        except ValueError as error:
            raise ValueError(f"The dataset does not fit {self.env_id}: {error}") from error
        return dataset

    def _fit_model(self, dataset: OfflineDataset) -> None:
        """
        Line 3: train the ensemble by maximum likelihood, or load the run folder's.

        The folder's model is reused only for the same dataset (content hash) and model settings, recorded in
        ``model/fingerprint.json`` next to it; anything else is refused, so a reused folder never hands back a pool
        built on other data. A model placed there without a fingerprint (the benchmark's shared ensemble, fitted
        by its caller on this dataset) is adopted and fingerprinted.
        """
        path = os.path.join(self.run_dir, "model", "ensemble.pt")
        fingerprint_path = os.path.join(self.run_dir, "model", "fingerprint.json")
        fingerprint = json.loads(
            json.dumps(
                {
                    "dataset_sha256": dataset.content_hash(),
                    "ensemble_kwargs": self.ensemble_kwargs,
                    "model_fit_kwargs": self.model_fit_kwargs,
                    "seed": self.seed,
                },
                default=repr,
            )
        )
        if os.path.exists(fingerprint_path):
            with open(fingerprint_path) as file:
                recorded = json.load(file)
            differing = sorted(key for key in fingerprint if recorded.get(key) != fingerprint[key])
            if differing:
                raise ValueError(
                    f"{self.run_dir} holds a model fitted with another {', '.join(differing)}; use another run_dir "
                    "(nothing there was changed)"
                )
        if os.path.exists(path):
            self.ensemble = ProbabilisticEnsemble.load(path, device=self.device)
        else:
            kwargs = {"seed": self.seed, "device": self.device, "verbose": self.verbose, **self.ensemble_kwargs}
            self.ensemble = ProbabilisticEnsemble(self.observation_space, self.action_space, **kwargs)  # type: ignore[arg-type]
            self.ensemble.fit(dataset, progress_bar=self.verbose > 0, **self.model_fit_kwargs)
            self.ensemble.save(path)
        if not os.path.exists(fingerprint_path):
            write_text_atomically(fingerprint_path, json.dumps(fingerprint, indent=2))

    def _offline_jobs(
        self, vectors: np.ndarray, dataset: OfflineDataset, start_path: str | None = None
    ) -> list[ReferenceVectorJob]:
        """
        Lines 4-8: one job per reference vector v_i, with its neighbours v_i+ and v_i-; each starts from the learner
        at ``start_path`` (the shared start), or anew.
        """
        fields = self._job_fields(dataset)
        if start_path is not None:
            # The lineage's initialization (and its behaviour cloning) is the shared start's.
            fields.update(start_path=start_path, start_blocks=self.shared_start_blocks, bc_steps=0, actions_path=None)
        jobs = []
        for i, vector in enumerate(vectors):
            plus, minus = neighbour_vectors(vector, self.epsilon)
            job = ReferenceVectorJob(
                index=i,
                reference_vector=(float(vector[0]), float(vector[1])),
                plus=(float(plus[0]), float(plus[1])),
                minus=(float(minus[0]), float(minus[1])),
                job_dir=os.path.join(self._jobs_dir(), f"ref{i}"),
                n_global_blocks=self.n_global_blocks,
                n_local_blocks=self.n_local_blocks,
                seed=None if self.seed is None else self.seed + 1000 * (i + 1),
                **fields,
                **self._job_overrides(i),
            )
            self._claim_job_dir(job)
            jobs.append(job)
        return jobs

    def _shared_start_job(self, dataset: OfflineDataset) -> ReferenceVectorJob:
        """
        The shared start (``shared_start_blocks``): one MOSAIC policy trained toward the middle reference vector,
        global blocks only (no snapshot), with the run's own seed (the vectors' are ``seed + 1000 (i + 1)``).
        """
        middle = reference_vectors(1, self.tau_a, self.tau_b)[0]
        vector = (float(middle[0]), float(middle[1]))
        job = ReferenceVectorJob(
            index=-1,
            reference_vector=vector,
            plus=vector,
            minus=vector,
            job_dir=os.path.join(self._jobs_dir(), "start"),
            n_global_blocks=self.shared_start_blocks,
            n_local_blocks=0,
            seed=self.seed,
            **self._job_fields(dataset),
        )
        self._claim_job_dir(job)
        return job

    def _jobs_dir(self) -> str:
        # A Ray worker on another node does not share this process's working folder: it needs absolute paths.
        run_dir = os.path.abspath(self.run_dir) if self.executor == "ray" else self.run_dir
        return os.path.join(run_dir, "offline")

    def _job_fields(self, dataset: OfflineDataset) -> dict[str, Any]:
        """The :class:`ReferenceVectorJob` fields every job of the offline stage shares (its data, model and learner)."""
        model_dir = os.path.join(os.path.dirname(self._jobs_dir()), "model")
        start_states_path = os.path.join(model_dir, "start_states.npy")
        if not os.path.exists(start_states_path):
            with atomic_path(start_states_path) as tmp, open(tmp, "wb") as file:
                np.save(file, dataset.observations)
        actions_path = os.path.join(model_dir, "dataset_actions.npy")
        if self.bc_steps and not os.path.exists(actions_path):
            with atomic_path(actions_path) as tmp, open(tmp, "wb") as file:
                np.save(file, dataset.actions)
        assert self.objective_scale is not None and self.kappa_value is not None
        mosaic_kwargs = {
            "kappa": self.kappa_value,
            "constraint_threshold": self.constraint_threshold,
            "reward_bounds": self.objective_scale.reward_bounds,
            "utility_bounds": self.objective_scale.utility_bounds,
            "horizon": self.objective_scale.horizon,
            "learning_rate": self.learning_rate,
            "batch_size": self.batch_size,
            "gamma": self.gamma,
            "tau": self.offline_tau,
            "policy_kwargs": self.policy_kwargs,
            "max_ent_coef": self.max_ent_coef,
            **self.mosaic_kwargs,
        }
        if self.offline_ent_coef_learning_rate is not None:
            # Only when set: the jobs recorded before this setting existed describe the same jobs.
            mosaic_kwargs["ent_coef_learning_rate"] = self.offline_ent_coef_learning_rate
        if self.critic_init == "data":
            assert self.ensemble is not None
            mosaic_kwargs["initial_q"] = dataset_mean_returns(
                self.ensemble, dataset, self.objective_scale, self.kappa_value, self.seed
            )
        return {
            "ensemble_path": os.path.join(model_dir, "ensemble.pt"),
            "start_states_path": start_states_path,
            "bc_steps": self.bc_steps,
            "actions_path": actions_path if self.bc_steps else None,
            "snapshot_averaging": self.snapshot_averaging,
            "env_id": self.env_id,
            "block_steps": self.block_steps,
            "rollout_length": self.offline_rollout_length,
            "rollout_batch_size": self.offline_rollout_batch_size,
            "n_model_eval_rollouts": self.n_model_eval_rollouts,
            "model_eval_horizon": self.model_eval_horizon,
            "mosaic_kwargs": mosaic_kwargs,
            "log_formats": self.log_formats,
            "device": self.device,
        }

    def _job_overrides(self, index: int) -> dict[str, Any]:
        """Extra :class:`ReferenceVectorJob` fields of job ``index``: none for HiP3; a baseline's learner and reward."""
        return {}

    @staticmethod
    def _claim_job_dir(job: ReferenceVectorJob) -> None:
        """Record the job next to its files; a folder that holds another configuration's job is an error, not a reuse."""
        os.makedirs(job.job_dir, exist_ok=True)
        path = os.path.join(job.job_dir, "job.json")
        description = job_to_dict(job)
        if os.path.exists(path):
            with open(path) as file:
                if not same_job(json.load(file), description):
                    raise ValueError(
                        f"{job.job_dir} holds a job with other settings; use another run_dir (nothing there was changed)"
                    )
            return
        write_text_atomically(path, json.dumps(description, indent=2))

    def _run_jobs(
        self, jobs: list[ReferenceVectorJob], progress_bar: bool, desc: str = "offline blocks", alone: bool = False
    ) -> list[dict[str, Any]]:
        """
        Lines 5-12 for every v_i: in parallel processes when ``n_jobs > 1``, as Ray tasks with ``executor="ray"``
        (each a job, or with ``pool_trainer="batched"`` a lockstep group of jobs unless ``alone``), with a progress
        bar over blocks named ``desc``.
        """
        total_blocks = sum(len(job.plan()) for job in jobs)
        bar = tqdm(total=total_blocks, desc=desc, unit="block", disable=not progress_bar)

        def blocks_done() -> int:
            return sum(read_progress(job.job_dir)["blocks_done"] for job in jobs)

        bar.update(blocks_done())
        in_this_process = self.n_jobs == 1 and self.executor == "process"
        batched = self.pool_trainer == "batched" and not alone
        if batched and in_this_process:
            records = run_reference_vector_jobs_in_lockstep(jobs, on_block=lambda: bar.update(blocks_done() - bar.n))
            bar.close()
            return records
        if in_this_process:
            records = []
            for job in jobs:
                records += run_reference_vector_job(job)
                bar.update(blocks_done() - bar.n)
            bar.close()
            return records
        if batched:
            groups = [jobs[first :: self.n_jobs] for first in range(min(self.n_jobs, len(jobs)))]
            calls = [partial(run_reference_vector_jobs_in_lockstep, group) for group in groups]
        else:
            calls = [partial(run_reference_vector_job, job) for job in jobs]
        with self._job_executor(len(calls)) as executor:
            futures = [executor.submit(call) for call in calls]
            pending = set(futures)
            while pending:
                _, pending = wait(pending, timeout=2.0, return_when=FIRST_COMPLETED)
                bar.update(blocks_done() - bar.n)
            records = [record for future in futures for record in future.result()]
        bar.close()
        # Job by job (a stable sort keeps each job's snapshots in their order), as the jobs run in this process.
        return sorted(records, key=lambda record: record["index"])

    @contextlib.contextmanager
    def _job_executor(self, n_tasks: int) -> Iterator[Executor]:
        """
        The executor of ``n_tasks`` tasks, each a reference-vector job or a lockstep group (see ``executor``); a Ray it
        started stops after.
        """
        if self.executor == "process":
            with process_executor(self.n_jobs) as executor:
                yield executor
            return
        num_gpus = 1.0 / n_tasks if get_device(self.device).type == "cuda" else 0.0
        address = os.environ.get("RAY_ADDRESS", "local")
        with ray_executor(address, self.n_jobs, os.path.abspath(self.run_dir), num_gpus=num_gpus) as executor:
            yield executor

    def _select_offline_policies(self, records: list[dict[str, Any]]) -> ParetoPool:
        """Line 13: the pool of all snapshots, cut to its top ``n_offline_policies`` by non-dominated sorting."""
        entries = []
        for record in records:
            with open(record["path"], "rb") as file:
                model_bytes = file.read()
            entries.append(
                PoolEntry(
                    name=record["name"],
                    objectives=np.asarray(record["objectives"]),
                    reference_vector=np.asarray(record["reference_vector"]),
                    step=record["step"],
                    model_bytes=model_bytes,
                    info={"phase": record["phase"], "reference_index": record["index"]},
                )
            )
        pool = ParetoPool(entries)
        return pool.top_k(min(self.n_offline_policies, len(pool)))

    # ================================================================== online: Algorithm 1, lines 14-27

    def finetune(
        self,
        env: gym.Env | VecEnv | str,
        total_timesteps: int,
        eval_env: gym.Env | str | None = None,
        callback: BaseCallback | None = None,
        progress_bar: bool = False,
        log_dir: str | None = None,
    ) -> "HiP3":
        """
        Fine-tune the pool online for ``total_timesteps`` real steps, the top-K selection rollouts included.

        :param env: the online task (an env, a single-env VecEnv or a gymnasium id such as ``"HopperNovel-v4"``).
        :param total_timesteps: the online budget in real env steps.
        :param eval_env: env for the evaluations every ``eval_freq`` steps (not counted in the budget); default: a
            new instance of ``env``'s id, or of ``env_id``.
        :param callback: extra SB3 callback(s) of the online learner.
        :param log_dir: folder of the online SB3 logs (default: ``<run_dir>/online``); fine-tuning the same pool on
            several tasks at once needs one each.
        """
        if self.pool is None:
            raise RuntimeError("finetune() needs a pool: call learn_offline() (or HiP3.load) first")
        if self.n_online_policies > len(self.pool):
            raise ValueError(f"n_online_policies={self.n_online_policies} exceeds the pool's {len(self.pool)} policies")
        assert self.ensemble is not None
        venv = self._online_vec_env(env)
        if eval_env is None:
            # The online env's id with its kwargs (gym.make(id) alone would drop e.g. a gravity override); the
            # base env's spec, since the user's own wrappers cannot always be rebuilt.
            spec = venv.envs[0].unwrapped.spec
            eval_env = gym.make(spec.id, **spec.kwargs) if spec is not None else gym.make(self.env_id)
        eval_env = Monitor(gym.make(eval_env) if isinstance(eval_env, str) else eval_env)
        # The Dyna loop retrains the model on this task's data: each fine-tuning starts from the offline model.
        online_ensemble = copy_ensemble(self.ensemble)

        self.arm_models, self.topk_steps, topk_transitions, topk_rollouts = self._select_online_policies(venv)  # line 15
        if self.keep_pool_policies:
            # Arm k: top-K policy k as the pool left it, arm K + k its fine-tuned copy (not in Alg. 1).
            self.arm_models = [self._copy_model(model) for model in self.arm_models] + self.arm_models
        # The evaluations count the states each of this run's arms acts in.
        self.predicted_arm_steps = np.zeros(len(self.arm_models), dtype=np.int64)
        if self.topk_steps >= total_timesteps:
            raise ValueError(f"The top-K selection used {self.topk_steps} of {total_timesteps} steps: raise the budget")
        self.bandit = self._make_bandit(len(self.arm_models), self.seed)  # line 16
        dyna = DynaCallback(  # lines 18-21, run by the learner's loop
            online_ensemble,
            self.env_id,
            model_train_freq=self.model_train_freq,
            rollout_length=self.online_rollout_length,
            rollout_batch_size=self.online_rollout_batch_size,
            model_retain_epochs=self.model_retain_epochs,
            action_fn=self._rollout_actions,
            fit_kwargs=self.model_fit_kwargs,
            # The offline model needs no first fit: roll it out from the first real states (Alg. 1 lines 18-21 at t=0).
            initial_rollout_states=INITIAL_ROLLOUT_STATES,
            seed=self.seed,
        )
        reads_u_hat = self.online_objective == "tradeoff" or self.uncertainty_brake > 0
        utility_fn = self._utility_fn(online_ensemble) if reads_u_hat else None
        horizon = self.deployment_horizon(_time_limit(venv))
        log_dir = log_dir or os.path.join(self.run_dir, "online")
        learner = self._make_learner(venv, dyna, total_timesteps, log_dir, utility_fn, horizon)
        # The selection's real steps were paid for from the budget: they are D_E's first transitions.
        assert learner.replay_buffer is not None
        for obs, next_obs, action, reward, done, infos in topk_transitions:
            learner.replay_buffer.add(obs, next_obs, learner.policy.scale_action(action), reward, done, infos)
        if self.warm_start_bandit:
            self._warm_start_bandit(topk_rollouts, horizon)
        evaluation = EvaluationCallback(
            eval_env,
            self.env_id,
            self.eval_freq,
            self.n_eval_episodes,
            policy=self,
            step_offset=self.topk_steps,
            eval_seed=evaluation_seed(self.seed),
            switch_steps=SWITCH_STEPS,
        )
        callbacks = [evaluation] + ([callback] if callback is not None else [])
        learner.learn(total_timesteps - self.topk_steps, callback=CallbackList(callbacks), progress_bar=progress_bar)
        self.bandit_probabilities = np.array(learner.probabilities)
        self.arm_updates = learner.arm_updates.copy()
        self.evaluations = evaluation.records
        return self

    def _online_vec_env(self, env: gym.Env | VecEnv | str) -> DummyVecEnv:
        if isinstance(env, str):
            if env not in gym.registry:
                raise ValueError(f"Unknown env id {env!r}")
            env_id = env
            env = DummyVecEnv([lambda: Monitor(gym.make(env_id))])
        elif isinstance(env, gym.Env):
            single = env
            env = DummyVecEnv([lambda: Monitor(single)])
        if not isinstance(env, DummyVecEnv) or env.num_envs != 1:
            raise ValueError("finetune() needs one online env (a gym.Env, an id or a DummyVecEnv of one env)")
        env.seed(self.seed)
        if env.observation_space.shape != self.observation_space.shape or env.action_space.shape != self.action_space.shape:
            raise ValueError(
                f"The online env's spaces {env.observation_space} / {env.action_space} do not match {self.env_id}'s "
                f"{self.observation_space} / {self.action_space}"
            )
        return env

    def _select_online_policies(self, venv: DummyVecEnv) -> tuple[list[SAC], int, list[Transition], list[Episodes]]:
        """
        Line 15: top ``n_online_policies`` of the pool.

        :return: the models, the real steps the selection used, the real transitions it saw, and each chosen model's
            own episodes (none where the selection took no real step).
        """
        assert self.pool is not None
        k, steps, transitions = self.n_online_policies, 0, []
        rollouts: list[Episodes] = []
        if self.topk_method == "pareto":
            chosen = self.pool.top_k(k).entries
        elif self.topk_method == "model":
            order = np.argsort(-self.pool.objectives[:, 0], kind="stable")[:k]
            chosen = [self.pool[int(i)] for i in order]
        elif self.topk_method == "fqe":
            if any("fqe" not in entry.info for entry in self.pool):
                raise ValueError(
                    "topk_method='fqe' needs the pool's FQE scores: build it with learn_offline(topk_method='fqe')"
                )
            order = np.argsort([-entry.info["fqe"] for entry in self.pool], kind="stable")[:k]
            chosen = [self.pool[int(i)] for i in order]
        else:
            # Read before the first stage, so that no real step is spent on a selection that cannot finish: the
            # finalists' episodes are the ones deployment compares.
            episode_length = self.deployment_horizon(_time_limit(venv)) if self.topk_finalists else None
            scores, seen_by = [], []
            for entry in self.pool:
                # Not entry.load_model: caching all pool models would keep every one of them in memory.
                model = self.pool_algorithm.load(io.BytesIO(entry.model_bytes), device=self.device)
                score, seen = self._short_rollouts(model, venv, self.topk_rollouts, self.topk_horizon)
                scores.append(score)
                seen_by.append(seen)
            order = np.argsort(-np.asarray(scores), kind="stable")
            if self.topk_finalists:
                assert episode_length is not None
                finalists, finals = order[: max(self.topk_finalists, k)], []
                for i in finalists.tolist():
                    model = self.pool_algorithm.load(io.BytesIO(self.pool[i].model_bytes), device=self.device)
                    score, seen = self._short_rollouts(model, venv, self.topk_finalist_episodes, episode_length)
                    finals.append(score)
                    seen_by[i] = seen_by[i] + seen
                order = np.concatenate([finalists[np.argsort(-np.asarray(finals), kind="stable")], order[len(finalists) :]])
            for episodes in seen_by:
                for episode in episodes:
                    steps += len(episode)
                    transitions += episode
            chosen = [self.pool[int(i)] for i in order[:k]]
            rollouts = [seen_by[int(i)] for i in order[:k]]
        # Fresh copies: fine-tuning must not change the pool's own snapshots.
        models = [self.pool_algorithm.load(io.BytesIO(entry.model_bytes), device=self.device) for entry in chosen]
        return models, steps, transitions, rollouts or [[] for _ in models]

    def deployment_horizon(self, time_limit: int | None) -> int:
        """
        The steps from an episode's start over which deployment compares a kept policy with its copy (with
        ``keep_pool_policies``): the measure that ranked the top K, the first ``topk_horizon`` steps, or with
        ``topk_finalists`` whole episodes (``time_limit``, the online env's).
        """
        if self.topk_finalists:
            if time_limit is None:
                raise ValueError("topk_finalists plays whole episodes: the online env needs a time limit")
            return int(time_limit)
        return self.topk_horizon

    def _warm_start_bandit(self, rollouts: list[Episodes], horizon: int) -> None:
        """
        The bandit's first observations: each top-K policy's selection episodes, each cut into the choices the bandit
        would hold (every ``bandit_horizon`` steps, rewarded with their discounted return), credited to arm k, the
        policy (kept as it acted there, with ``keep_pool_policies``, whose episode returns they also are: the first
        ``horizon`` steps of those that ranked it, the finalist episodes with ``topk_finalists``).
        """
        assert self.bandit is not None
        for k, episodes in enumerate(rollouts):
            for episode in episodes:
                observations = [obs[0] for obs, *_ in episode]
                rewards = [float(reward[0]) for _, _, _, reward, _, _ in episode]
                dones = [bool(done[0]) for _, _, _, _, done, _ in episode]
                for context, value in held_choice_returns(observations, rewards, dones, self.bandit_horizon, self.gamma):
                    self.bandit.update(k, context, value)
            if isinstance(self.bandit, PolicyExpansionBandit):
                # The kept side's returns on the measure that ranked the top K, as the copies' are measured
                # (HierarchicalSAC's episode_horizon). Ranked on whole episodes and deployed on cut ones, a finalist
                # that stands loses to one that earns fast and falls (benchmarks/results/topk_replay-midi*).
                measured = episodes[-self.topk_finalist_episodes :] if self.topk_finalists else episodes
                for episode in measured:
                    self.bandit.record_return(k, float(sum(float(step[3][0]) for step in episode[:horizon])))

    def _make_bandit(self, n_arms: int, seed: int | None) -> BaseBandit:
        """The online bandit over ``n_arms`` arms: ``bandit``, or over kept pool policies a PolicyExpansionBandit of it."""
        obs_dim = int(np.prod(self.observation_space.shape))
        kwargs = {"seed": seed, **self.bandit_kwargs}
        if not self.keep_pool_policies:
            return make_bandit(self.bandit_name, n_arms, obs_dim, **kwargs)
        policy_bandit = make_bandit(self.bandit_name, n_arms // 2, obs_dim, **kwargs)
        return PolicyExpansionBandit(policy_bandit, window=self.deployment_window, deploy=self.deployment_choice)

    def _copy_model(self, model: SAC) -> SAC:
        """An independent copy of a pool model (through its SB3 zip)."""
        buffer = io.BytesIO()
        model.save(buffer)
        buffer.seek(0)
        return self.pool_algorithm.load(buffer, device=self.device)

    def _short_rollouts(
        self, model: BaseAlgorithm, venv: DummyVecEnv, n_episodes: int, horizon: int
    ) -> tuple[float, Episodes]:
        """
        Mean return of ``n_episodes`` real deterministic episodes truncated at ``horizon`` steps, and each episode's
        transitions.

        A transition is SB3's ``ReplayBuffer.add`` arguments with the env's (unscaled) action; a done step's next
        observation is the terminal one, and an episode cut at the horizon is not marked done.
        """
        returns, episodes = [], []
        for _ in range(n_episodes):
            obs, total, transitions = np.asarray(venv.reset()), 0.0, []
            for _ in range(horizon):
                action, _ = model.predict(obs, deterministic=True)
                next_obs, reward, done, infos = venv.step(action)
                real_next_obs = np.asarray(next_obs).copy()
                if done[0]:
                    real_next_obs[0] = infos[0]["terminal_observation"]
                transitions.append((obs, real_next_obs, np.asarray(action), reward, done, infos))
                obs = np.asarray(next_obs)
                total += float(reward[0])
                if done[0]:
                    break
            returns.append(total)
            episodes.append(transitions)
        return float(np.mean(returns)), episodes

    def _utility_fn(self, ensemble: ProbabilisticEnsemble) -> UtilityFn:
        """u_hat = exp(-u / kappa) of ``ensemble`` (retrained online in place) on policy-scaled actions, differentiable."""
        assert self.kappa_value is not None
        kappa = self.kappa_value
        low = th.as_tensor(self.action_space.low, dtype=th.float32)
        span = th.as_tensor(self.action_space.high - self.action_space.low, dtype=th.float32)

        def utility(observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
            env_actions = low.to(actions.device) + 0.5 * (actions + 1.0) * span.to(actions.device)
            u = ensemble.uncertainty_of(observations, env_actions, differentiable=True).to(observations.device)
            return th.exp(-u / kappa).unsqueeze(1)

        return utility

    def _make_learner(
        self,
        venv: DummyVecEnv,
        dyna: DynaCallback,
        total_timesteps: int,
        log_dir: str,
        utility_fn: UtilityFn | None,
        deployment_horizon: int,
    ) -> HierarchicalSAC:
        assert self.bandit is not None
        n_frozen = self.n_online_policies if self.keep_pool_policies else 0
        learner = HierarchicalSAC(
            self.arm_models[n_frozen:],
            venv,
            self.bandit,
            dyna,
            ent_coef_init=None if self.ent_coef == "auto" else float(self.ent_coef.split("_")[1]),
            max_ent_coef=self.max_ent_coef,
            utility_fn=utility_fn,
            tradeoff=self.online_objective in ("tradeoff", "tradeoff_start"),
            utility_bonus=self.online_objective == "tradeoff",
            uncertainty_brake=self.uncertainty_brake,
            anchor_coef=self.anchor_coef,
            behaviour_anchor=self.behaviour_anchor,
            conservative_coef=self.conservative_coef,
            anchor_steps=self.anchor_steps,
            frozen_models=self.arm_models[:n_frozen],
            bandit_horizon=self.bandit_horizon,
            episode_horizon=deployment_horizon if self.keep_pool_policies else None,
            deployment_test_every=self.deployment_test_every,
            learning_rate=self.learning_rate,
            buffer_size=max(total_timesteps, 1),
            batch_size=self.batch_size,
            tau=self.tau,
            gamma=self.gamma,
            gradient_steps=self.gradient_steps,
            replay_buffer_class=MixedReplayBuffer,
            replay_buffer_kwargs={"real_ratio": self.real_ratio},
            seed=self.seed,
            device=self.device,
            verbose=self.verbose,
        )
        formats = ["stdout", *self.log_formats] if self.verbose else list(self.log_formats)
        learner.set_logger(configure(log_dir, formats))
        return learner

    # ================================================================== acting

    def _bandit_arms(self, observations: np.ndarray, deterministic: bool) -> np.ndarray:
        """The arm the bandit rates highest in each state (argmax of its probabilities), shape (n,)."""
        assert self.bandit is not None
        return self._highest(np.atleast_2d(self.bandit.probabilities(observations)), deterministic)

    def _highest(self, probabilities: np.ndarray, deterministic: bool) -> np.ndarray:
        """Each row's most probable arm of (n, arms) probabilities, shape (n,)."""
        if deterministic:
            # Ties (all arms, before any bandit update) go to the best-ranked top-K policy, arm 0.
            return probabilities.argmax(axis=1)
        # Random tie-breaking, as the bandit's own select().
        return (probabilities + 1e-12 * self._tie_breaker.random(probabilities.shape)).argmax(axis=1)

    def _arm_actions(self, observations: np.ndarray, arms: np.ndarray, deterministic: bool) -> np.ndarray:
        """Each state's action from its arm's policy: observations (n, obs_dim), arms (n,) to actions (n, act_dim)."""
        actions = np.zeros((len(observations), *self.action_space.shape), dtype=np.float32)
        n_kept = self.n_online_policies if self.keep_pool_policies else 0
        for arm in np.unique(arms).tolist():
            rows = arms == arm
            # A kept pool policy acts as the pool scored it (HierarchicalSAC's real steps too).
            model = self.arm_models[arm]
            actions[rows] = model.predict(observations[rows], deterministic=deterministic or arm < n_kept)[0]
        return actions

    def _rollout_actions(self, observations: np.ndarray) -> np.ndarray:
        """The model rollouts' actions: the bandit's policy per state, sampled, acting as fine-tuning does (a copy)."""
        observations = np.asarray(observations, dtype=np.float32).reshape(-1, *self.observation_space.shape)
        if isinstance(self.bandit, PolicyExpansionBandit):
            # The policy bandit's choice, as fine-tuning's (deployment may choose otherwise: deployment_choice).
            policies = self._highest(np.atleast_2d(self.bandit.policy_probabilities(observations)), deterministic=False)
            arms = policies + self.n_online_policies
        else:
            arms = self._bandit_arms(observations, deterministic=False)
        return self._arm_actions(observations, arms, deterministic=False)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        Act hierarchically: the bandit picks a policy per state, the policy picks the action (SB3's signature).

        With ``bandit_horizon`` H > 1 the bandit's choice is held for H calls, as in fine-tuning: ``state`` is then
        (arm, calls left) per env, each shape (n,), to pass back as SB3's ``evaluate_policy`` does with a recurrent
        policy's; a new choice is made where ``episode_start`` is set or the choice has run out, and everywhere
        when ``state`` is None.

        :param observation: (obs_dim,) or (n, obs_dim).
        :return: actions (action_dim,) or (n, action_dim), and the state (None when H = 1).
        """
        if self.bandit is None or not self.arm_models:
            raise RuntimeError("predict() needs the online policies: call finetune() (or HiP3.load) first")
        observation = np.asarray(observation)
        if observation.shape[-len(self.observation_space.shape) :] != self.observation_space.shape:
            raise ValueError(
                f"predict() expects observations of shape {self.observation_space.shape} or (n, "
                f"{', '.join(map(str, self.observation_space.shape))}) for {self.env_id}, got {observation.shape}"
            )
        single = observation.ndim == len(self.observation_space.shape)
        observations = np.asarray(observation, dtype=np.float32).reshape(-1, *self.observation_space.shape)
        if self.bandit_horizon == 1:
            arms, next_state = self._bandit_arms(observations, deterministic), None
        else:
            n = len(observations)
            arms, left = (np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)) if state is None else state
            arms, left = arms.copy(), left.copy()
            choose = left <= 0
            if episode_start is not None:
                choose |= np.asarray(episode_start, dtype=bool).reshape(n)
            if choose.any():
                arms[choose] = self._bandit_arms(observations[choose], deterministic)
                left[choose] = self.bandit_horizon
            next_state = (arms, left - 1)
        actions = self._arm_actions(observations, arms, deterministic)
        if len(self.predicted_arm_steps) != len(self.arm_models):
            self.predicted_arm_steps = np.zeros(len(self.arm_models), dtype=np.int64)
        self.predicted_arm_steps += np.bincount(arms, minlength=len(self.arm_models))
        return (actions[0] if single else actions), next_state

    # ================================================================== persistence

    def save(self, path: str | os.PathLike) -> None:
        """
        Write everything needed to act: config, ensemble, pool, fine-tuned policies, bandit, curves.

        One zip, written atomically; the policies inside are SB3 zips. The online stage's replay buffers and
        temperatures are not kept: a later :meth:`finetune` starts again from the pool.
        """
        with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w") as archive:
            state = {
                "format": FORMAT,
                "config": self.config,
                "kappa_value": self.kappa_value,
                "objective_scale": None if self.objective_scale is None else dataclasses.asdict(self.objective_scale),
                "n_arms": len(self.arm_models),
                "topk_steps": self.topk_steps,
                "arm_updates": self.arm_updates.tolist(),
                "bandit_class": None if self.bandit is None else self.bandit_name,
            }
            # JSON for people, pickle for load(): the config may hold classes (an activation in policy_kwargs).
            archive.writestr("hip3.json", json.dumps(state, indent=2, default=repr))
            archive.writestr("config.pkl", pickle.dumps(self.config))
            if self.ensemble is not None:
                buffer = io.BytesIO()
                self.ensemble.save(buffer)
                archive.writestr("ensemble.pt", buffer.getvalue())
            if self.pool is not None:
                with tempfile.TemporaryDirectory() as tmp_dir:
                    pool_path = os.path.join(tmp_dir, "pool.zip")
                    self.pool.save(pool_path)
                    archive.write(pool_path, "pool.zip")
            for i, model in enumerate(self.arm_models):
                buffer = io.BytesIO()
                model.save(buffer)
                archive.writestr(f"online/policy-{i}.zip", buffer.getvalue())
            if self.bandit is not None:
                archive.writestr("online/bandit.pkl", pickle.dumps(self.bandit.state_dict()))
            archive.writestr("online/evaluations.csv", pd.DataFrame(self.evaluations).to_csv(index=False))
            buffer = io.BytesIO()
            np.save(buffer, self.bandit_probabilities)
            archive.writestr("online/bandit_probabilities.npy", buffer.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike, device: str = "auto", run_dir: str | None = None) -> "HiP3":
        """
        Load a HiP3 written by :meth:`save`; ``predict`` then acts exactly as the saved one did.

        :raises ValueError: if the file is not a HiP3 zip or is corrupted.
        """
        path = os.fspath(path)
        if not os.path.exists(path):
            raise FileNotFoundError(f"No HiP3 file at {path}")
        try:
            with zipfile.ZipFile(path) as archive:
                state = json.loads(archive.read("hip3.json"))
                if state.get("format") != FORMAT:
                    raise ValueError(f"unknown format {state.get('format')!r}")
                # Where its jobs would run is this machine's choice, not the file's: one saved on Ray loads without it.
                config = {
                    **pickle.loads(archive.read("config.pkl")),
                    "device": device,
                    "run_dir": run_dir,
                    "executor": "process",
                }
                hip3 = cls(**config)
                hip3.kappa_value = state["kappa_value"]
                scale = state["objective_scale"]
                hip3.objective_scale = (
                    None
                    if scale is None
                    else ObjectiveScale(tuple(scale["reward_bounds"]), tuple(scale["utility_bounds"]), scale["horizon"])
                )
                hip3.topk_steps = state["topk_steps"]
                hip3.arm_updates = np.asarray(state["arm_updates"], dtype=np.int64)
                names = set(archive.namelist())
                if "ensemble.pt" in names:
                    hip3.ensemble = ProbabilisticEnsemble.load(io.BytesIO(archive.read("ensemble.pt")), device=device)
                if "pool.zip" in names:
                    with tempfile.TemporaryDirectory() as tmp_dir:
                        archive.extract("pool.zip", tmp_dir)
                        hip3.pool = ParetoPool.load(os.path.join(tmp_dir, "pool.zip"))
                hip3.arm_models = [
                    cls.pool_algorithm.load(io.BytesIO(archive.read(f"online/policy-{i}.zip")), device=device)
                    for i in range(state["n_arms"])
                ]
                if state["bandit_class"] is not None:
                    hip3.bandit = hip3._make_bandit(state["n_arms"], None)
                    hip3.bandit.load_state_dict(pickle.loads(archive.read("online/bandit.pkl")))
                evaluations = pd.read_csv(io.BytesIO(archive.read("online/evaluations.csv"))) if state["n_arms"] else None
                hip3.evaluations = [] if evaluations is None or evaluations.empty else evaluations.to_dict("records")
                hip3.bandit_probabilities = np.load(io.BytesIO(archive.read("online/bandit_probabilities.npy")))
        except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, pickle.UnpicklingError, ValueError) as error:
            raise ValueError(f"{path} is not a readable HiP3 zip: {error}") from error
        return hip3
