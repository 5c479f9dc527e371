"""
How each method is built and run, once: the pieces that both faces, ``python -m sb3_hip3.train`` (hyper-parameters from
the method's own YAML) and the benchmark's runners (every method on HiP3's preset budget), call.

A face decides where the settings come from, where the files go and what it draws; a recipe turns settings into a
model and runs it. The settings a recipe takes are the method's constructor arguments, named as in its YAML file
(``hyperparams/<method>.yml``), so a face passes a YAML block through unchanged.
"""

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor

from sb3_hip3.baselines import MBPO, MOPO, LinearScalarizationPool
from sb3_hip3.common.evaluation import EvaluationCallback, evaluation_seed
from sb3_hip3.data import OfflineDataset
from sb3_hip3.dynamics import ModelEnvVecEnv, ProbabilisticEnsemble
from sb3_hip3.hip3 import HiP3

#: The online learners :func:`make_online_learner` builds.
ONLINE_LEARNERS = ("sac", "mbpo", "mopo_mbpo")
#: The pool builders :func:`make_pool_builder` builds (HiP3's offline stage with MOSAIC, or with SAC per penalty).
POOL_BUILDERS = {"hip3": HiP3, "ls_pool": LinearScalarizationPool}


def fit_ensemble(
    env_id: str,
    dataset: OfflineDataset,
    ensemble_kwargs: dict[str, Any],
    fit_kwargs: dict[str, Any] | None = None,
    seed: int | None = None,
    device: str = "auto",
    progress_bar: bool = False,
) -> ProbabilisticEnsemble:
    """
    A :class:`ProbabilisticEnsemble` for ``env_id``'s spaces, fitted to ``dataset``.

    :param ensemble_kwargs: its constructor arguments (``n_models``, ``hidden_sizes``, ``uncertainty`` ...).
    :param fit_kwargs: :meth:`ProbabilisticEnsemble.fit`'s (``max_epochs`` ...).
    """
    env = gym.make(env_id)
    assert isinstance(env.observation_space, gym.spaces.Box) and isinstance(env.action_space, gym.spaces.Box)
    ensemble = ProbabilisticEnsemble(env.observation_space, env.action_space, seed=seed, device=device, **ensemble_kwargs)
    ensemble.fit(dataset, progress_bar=progress_bar, **(fit_kwargs or {}))
    env.close()
    return ensemble


def train_mopo(
    ensemble: ProbabilisticEnsemble,
    dataset: OfflineDataset,
    env_id: str,
    rollout_length: int,
    rollout_batch_size: int,
    penalty_coef: float,
    updates: int,
    sac_kwargs: dict[str, Any],
    log_dir: str,
    log_formats: Sequence[str] = ("csv",),
    policy: str | type = "MlpPolicy",
    seed: int | None = None,
    device: str = "auto",
    verbose: int = 0,
    log_interval: int = 4,
    progress_bar: bool = False,
) -> MOPO:
    """
    MOPO's offline stage: SAC on the model env started from the dataset's states, reward ``r_hat - penalty_coef u``.

    :param rollout_length: h, the model rollouts' horizon.
    :param rollout_batch_size: parallel model rollouts (the model VecEnv's n_envs).
    :param updates: SAC gradient updates (one per model VecEnv step, so ``updates * rollout_batch_size`` model steps).
    :param sac_kwargs: MOPO's constructor arguments (learning rate, batch size, tau, network sizes, ``real_ratio``:
        the dataset's share of each batch ...).
    :param log_dir: folder of its SB3 logs, in ``log_formats``.
    :param log_interval: SB3's, in model episodes (each only h steps long).
    """
    model_env = ModelEnvVecEnv(
        ensemble, dataset.observations, env_id=env_id, horizon=rollout_length, n_envs=rollout_batch_size, seed=seed
    )
    mopo = MOPO(policy, model_env, penalty_coef=penalty_coef, seed=seed, device=device, verbose=verbose, **sac_kwargs)
    if mopo.real_ratio > 0:
        mopo.set_dataset(dataset)
    mopo.set_logger(configure(log_dir, list(log_formats)))
    mopo.learn(updates * rollout_batch_size, log_interval=log_interval, progress_bar=progress_bar)
    return mopo


def make_online_learner(
    method: str,
    env: gym.Env,
    env_id: str,
    hyperparams: dict[str, Any],
    policy: str | type = "MlpPolicy",
    offline: tuple[SAC, ProbabilisticEnsemble] | None = None,
    seed: int | None = None,
    device: str = "auto",
    verbose: int = 0,
) -> SAC:
    """
    The online learner of ``method``: ``"sac"`` and ``"mbpo"`` from scratch, ``"mopo_mbpo"`` MBPO from an offline
    policy and its world model (:meth:`MBPO.from_offline`).

    :param env: the online env (real steps).
    :param env_id: the offline task's id, whose termination function MBPO's model env uses.
    :param hyperparams: the learner's constructor arguments (``sac.yml`` / ``mbpo.yml`` keys).
    :param offline: for ``"mopo_mbpo"``: the offline SAC (MOPO) and the ensemble it was trained in.
    """
    common: dict[str, Any] = {"seed": seed, "device": device, "verbose": verbose}
    if method == "sac":
        return SAC(policy, env, **common, **hyperparams)
    if method == "mbpo":
        return MBPO(policy, env, env_id=env_id, **common, **hyperparams)
    if method == "mopo_mbpo":
        if offline is None:
            raise ValueError("mopo_mbpo fine-tunes an offline policy: pass offline=(mopo, ensemble)")
        return MBPO.from_offline(offline[0], env, offline[1], env_id=env_id, **common, **hyperparams)
    raise ValueError(f"Unknown online learner {method!r}: expected one of {', '.join(ONLINE_LEARNERS)}")


def learn_online(
    model: SAC,
    task_env: str,
    score_env_id: str,
    n_timesteps: int,
    eval_freq: int,
    n_eval_episodes: int,
    log_dir: str,
    log_formats: Sequence[str] = ("csv",),
    seed: int | None = None,
    switch_steps: Sequence[int] = (),
    progress_bar: bool = False,
) -> list[dict[str, Any]]:
    """
    ``n_timesteps`` real steps of ``model``, its learning curve measured on a second instance of ``task_env``.

    :param score_env_id: the env whose D4RL reference returns normalize the score (the same family as ``task_env``).
    :param seed: the run's seed; the evaluation episodes take :func:`~sb3_hip3.common.evaluation.evaluation_seed`'s.
    :param switch_steps: extra evaluations at these learner steps after the first update (the switch's first steps).
    :return: the evaluation records (``online_steps``, ``return``, ``normalized_score`` ...).
    """
    model.set_logger(configure(log_dir, list(log_formats)))
    evaluation = EvaluationCallback(
        Monitor(gym.make(task_env)),
        score_env_id,
        eval_freq,
        n_eval_episodes,
        eval_seed=evaluation_seed(seed),
        switch_steps=tuple(switch_steps),
    )
    model.learn(n_timesteps, callback=evaluation, progress_bar=progress_bar)
    return evaluation.records


def make_pool_builder(method: str, env_id: str, hyperparams: dict[str, Any], **kwargs: Any) -> HiP3:
    """
    HiP3 (``"hip3"``) or the linear-scalarization pool (``"ls_pool"``, its ``penalties`` among ``hyperparams``).

    :param hyperparams: the constructor arguments of ``hip3.yml`` / ``ls_pool.yml`` (without ``n_timesteps``).
    :param kwargs: the run's own arguments (``run_dir``, ``n_jobs``, ``seed``, ``device``, ``verbose``, ``log_formats``).
    """
    if method not in POOL_BUILDERS:
        raise ValueError(f"Unknown pool builder {method!r}: expected one of {', '.join(POOL_BUILDERS)}")
    return POOL_BUILDERS[method](env_id, **kwargs, **hyperparams)
