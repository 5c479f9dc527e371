"""
The benchmark protocol (PROTOCOL.md) as a list of independent, resumable jobs on a local process pool.

    python -m sb3_hip3.benchmark --preset mini --data-dir ../shared/datasets --seeds 0 1 2 --jobs 2

Jobs are (method, dataset, task, seed). Offline artifacts (datasets, ensembles, pools, MOPO policies) are computed once
per (dataset, seed) and shared by every method and task that uses them. Every finished job leaves ``done.json`` with a
hash of the settings it ran with and is never rerun while they stay the same; an interrupted benchmark started again
goes on with what is missing, and a job whose settings changed (an edit of a YAML key it reads, its method's
:data:`METHOD_REVISIONS`) runs again instead of mixing old and new numbers. Results go to
``<out>/<preset>/``: ``runs.csv`` (one row per evaluation), ``REPORT.md`` (mean +- std of the final normalized score
per cell, the best per row in bold, the budgets next to Table 6's) and one learning-curve PNG per cell.

Every method gets the same scaled budget, taken from ``hyperparams/hip3.yml``'s preset: the same online env steps
(HiP3's top-K rollouts included), the same updates per env step, the same offline updates where there is an offline
stage, and the same network sizes.
"""

import argparse
import contextlib
import hashlib
import json
import multiprocessing
import os
import shutil
import sys
import tempfile
import time
import traceback
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import gymnasium as gym
import numpy as np
import pandas as pd
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from tqdm.auto import tqdm

import sb3_hip3  # noqa: F401  (registers the novel envs)
from sb3_hip3.baselines import MBPO, MOPO, MOPO_CONFIGS, LinearScalarizationPool
from sb3_hip3.baselines.mbpo import MBPO_ROLLOUT_SCHEDULES
from sb3_hip3.baselines.mopo import MOPO_UNCERTAINTY
from sb3_hip3.common.evaluation import SWITCH_STEPS, EvaluationCallback, evaluation_seed
from sb3_hip3.common.families import env_family
from sb3_hip3.common.hyperparams import PRESETS, load_hyperparams
from sb3_hip3.common.io import atomic_path
from sb3_hip3.data import DATASET_KINDS, load_dataset, make_dataset
from sb3_hip3.dynamics import ModelEnvVecEnv, ProbabilisticEnsemble
from sb3_hip3.dynamics.dyna import INITIAL_ROLLOUT_STATES
from sb3_hip3.envs import novel_env_id
from sb3_hip3.hip3 import HiP3
from sb3_hip3.hip3.diagnostics import POOL_COLUMNS, pool_table
from sb3_hip3.peers import ensure_d3rlpy_venv, run_d3rlpy

METHODS = ("hip3", "sac", "mbpo", "mopo_mbpo", "ls_pool", "d3rlpy_calql", "d3rlpy_iql")
#: External peers, run in their own virtual environment (sb3_hip3.peers); they need no world model.
PEER_METHODS = ("d3rlpy_calql", "d3rlpy_iql")
DEFAULT_METHODS = ("hip3", "sac", "mbpo", "mopo_mbpo")
#: Methods that learn online from scratch and never read the dataset: their job in one cell is the same run as in any
#: other cell of the env (same settings, task and seed), so it is computed once and the other cells copy its result
#: (their ``done.json`` names it in ``same_as``).
DATASET_FREE_METHODS = ("sac", "mbpo")
#: The datasets x envs tracked first (PROTOCOL.md).
TRACKED_CELLS = (
    ("Hopper-v4", "random"),
    ("Hopper-v4", "medium-replay"),
    ("HalfCheetah-v4", "random"),
    ("HalfCheetah-v4", "medium-replay"),
)
TASKS = ("same", "novel")
FAMILY_ENV_IDS = {"hopper": "Hopper-v4", "halfcheetah": "HalfCheetah-v4", "walker2d": "Walker2d-v4"}
#: Part of the settings hash of each method's offline and online jobs: raised when a code change alters what that
#: method computes, so that its finished results are recomputed rather than reported next to new ones. A change in
#: code several methods run raises each of them: the Dyna engine (hip3, ls_pool, mbpo, mopo_mbpo), the evaluation
#: (``EvaluationCallback``, ``evaluation_seed``: all of them).
METHOD_REVISIONS = {"hip3": 3, "ls_pool": 3, "sac": 2, "mbpo": 2, "mopo_mbpo": 3, "d3rlpy_calql": 2, "d3rlpy_iql": 2}
_SAC_KEYS = (
    "learning_rate", "batch_size", "gamma", "tau", "policy_kwargs", "gradient_steps", "n_timesteps", "eval_freq",
    "n_eval_episodes",
)  # fmt: skip
_DYNA_KEYS = (
    "ensemble_kwargs", "model_fit_kwargs", "model_train_freq", "online_rollout_batch_size", "model_retain_epochs",
    "real_ratio",
)  # fmt: skip
_OFFLINE_BUDGET_KEYS = ("n_reference_vectors", "n_global_blocks", "n_local_blocks", "block_steps")
_PEER_KEYS = ("policy_kwargs", "gradient_steps", "n_timesteps", "eval_freq", "n_eval_episodes", *_OFFLINE_BUDGET_KEYS)
#: The keys of HiP3's preset (hip3.yml) each method's jobs read, None for all: its settings hash covers these only, so
#: an edit of HiP3's own keys does not rerun the baselines. The jobs read their settings through
#: :func:`method_settings`, so a key missing here fails with a KeyError instead of going unhashed.
METHOD_SETTINGS: dict[str, tuple[str, ...] | None] = {
    "hip3": None,
    "ls_pool": None,
    "sac": _SAC_KEYS,
    "mbpo": _SAC_KEYS + _DYNA_KEYS,
    "mopo_mbpo": _SAC_KEYS + _DYNA_KEYS + _OFFLINE_BUDGET_KEYS + ("offline_rollout_batch_size", "offline_tau"),
    "d3rlpy_calql": _PEER_KEYS,
    "d3rlpy_iql": _PEER_KEYS,
}
#: Methods that start online from an offline policy, whose first online steps ``switch.csv`` follows.
SWITCH_METHODS = ("hip3", "mopo_mbpo")
SWITCH_COLUMNS = ("method", "env", "dataset", "task", "seed", "online_steps", "normalized_score")
#: Real same-task episodes per pool policy in ``pools.csv``.
POOL_EPISODES = 5
RUN_COLUMNS = ("method", "env", "dataset", "task", "seed", "online_steps", "normalized_score", "return", "wall_s")
#: HiP3 variants per ablation (paper Fig. 4, 5, 11, Tables 9, 10 and psi): name suffix -> HiP3 overrides.
ABLATIONS: dict[str, dict[str, dict[str, Any]]] = {
    # The preset's bandit_kwargs are LinUCB's (omega, its learning rate); the other bandits run with their defaults.
    "bandit": {
        "bandit=linucb": {"bandit": "linucb"},
        **{
            f"bandit={name}": {"bandit": name, "bandit_kwargs": "dict()"}
            for name in ("best", "ucb", "ucb_tuned", "exp_weight")
        },
    },
    "k": {f"K={k}": {"n_online_policies": k} for k in (1, 3, 5, 10)},
    "refvec": {f"refvec={n}": {"n_reference_vectors": n} for n in (2, 4, 5)},
    "pool": {"with pool": {}, "without pool": {"n_reference_vectors": 1, "n_online_policies": 1}},
    "topk": {f"topk={method}": {"topk_method": method} for method in ("online", "pareto", "model", "fqe")},
    "psi": {"psi=0.985": {"constraint_threshold": 0.985}, "psi=-0.999": {"constraint_threshold": -0.999}},
    "online": {f"online={objective}": {"online_objective": objective} for objective in ("reward", "tradeoff")},
    # MOSAIC's ascent step: MGDA's weights as they are (Alg. 2) or at unit weight (MOSAIC's ascent_scale).
    "ascent": {"ascent=mgda": {}, "ascent=unit": {"mosaic_kwargs": "dict(ascent_scale='unit')"}},
    # mini's budget: 10,000 real steps, the decaying anchor released at half of it.
    "anchor": {
        "anchor=0": {"anchor_coef": 0.0},
        "anchor=0.5": {"anchor_coef": 0.5},
        "anchor=0.5 to 0 over 5000": {"anchor_coef": 0.5, "anchor_steps": 5000},
    },
    # Alg. 1 line 6: SB3's initialization or P3's behaviour cloning. 10,000 steps: on Hopper medium-replay at 128 units
    # the held-out squared error is within 5 % of its 20,000-step value (25 s on one core; behaviour_cloning.md).
    "init": {"init=sb3": {}, "init=bc": {"bc_steps": 10_000}},
}
#: HiP3 settings that change only the online stage: variants differing in these share one offline pool.
ONLINE_ONLY_KEYS = frozenset(
    (
        "n_timesteps",
        "n_online_policies",
        "topk_method",
        "topk_rollouts",
        "topk_horizon",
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
        "anchor_steps",
        "eval_freq",
        "n_eval_episodes",
    )
)
#: Opt-in HiP3 settings at the value that leaves Algorithm 1 as it was before the option existed. A job's settings leave
#: them out, so adding such an option keeps the results made without it (the code path is the same; a change of that
#: path bumps the method's revision instead).
NEUTRAL_SETTINGS: dict[str, Any] = {
    "online_objective": "reward",
    "uncertainty_brake": 0.0,
    "anchor_coef": 0.0,
    "anchor_steps": None,
    "bc_steps": 0,
}


@dataclass(frozen=True)
class Job:
    """One unit of work: ``kind`` is ``"dataset"``, ``"ensemble"``, ``"offline"`` or ``"online"``."""

    kind: str
    method: str
    env_id: str
    dataset: str
    seed: int
    task: str = ""
    variant: str = ""
    overrides: tuple[tuple[str, Any], ...] = field(default=())

    @property
    def name(self) -> str:
        parts = [self.kind, self.method, env_family(self.env_id), self.dataset, self.task, self.variant, f"seed{self.seed}"]
        return "-".join(part.replace(" ", "_").replace("=", "") for part in parts if part)


@dataclass
class Layout:
    """Where a benchmark of preset ``preset`` keeps its files, all under ``root`` (``<out>/<preset>``)."""

    root: str
    data_dir: str | None
    preset: str = "mini"
    #: The folder holding this preset's grid (``<preset>``) and ablations (``<preset>-ablation-<a>``): an online job
    #: finished in one of them with the same settings as a job here is that job's result (``K=3`` of the K ablation
    #: is the grid's HiP3 when the preset's K is 3). None: look nowhere else.
    results_root: str | None = None

    def sibling_roots(self) -> list[tuple[str, str | None]]:
        """The other results folders of this preset under ``results_root``, each with its ablation (None: the grid)."""
        if self.results_root is None:
            return []
        roots: list[tuple[str, str | None]] = [(os.path.join(self.results_root, self.preset), None)]
        roots += [(os.path.join(self.results_root, f"{self.preset}-ablation-{name}"), name) for name in ABLATIONS]
        here = os.path.abspath(self.root)
        return [(root, ablation) for root, ablation in roots if os.path.abspath(root) != here and os.path.isdir(root)]

    def dataset_path(self, env_id: str, kind: str) -> str:
        name = f"{env_family(env_id)}-{kind}.npz"
        if self.data_dir is not None and os.path.exists(os.path.join(self.data_dir, name)):
            return os.path.join(self.data_dir, name)
        return os.path.join(self.root, "datasets", name)

    def artifacts(self, env_id: str, kind: str, seed: int) -> str:
        return os.path.join(self.root, "artifacts", f"{env_family(env_id)}-{kind}", f"seed{seed}")

    def ensemble_path(self, env_id: str, kind: str, seed: int) -> str:
        return os.path.join(self.artifacts(env_id, kind, seed), "ensemble.pt")

    def offline_dir(self, job: Job) -> str:
        """The offline artifacts of ``job``'s method, keyed by the offline settings (shared by its online jobs)."""
        overrides = tuple((key, value) for key, value in job.overrides if key not in ONLINE_ONLY_KEYS)
        offline_job = Job("offline", job.method, job.env_id, job.dataset, job.seed, overrides=overrides)
        key = settings_hash(offline_job, self.preset)[:8]
        return os.path.join(self.artifacts(job.env_id, job.dataset, job.seed), f"{job.method}-{key}")

    def job_dir(self, job: Job) -> str:
        return os.path.join(self.root, "jobs", job.name)


def has_current_result(job: Job, layout: Layout) -> bool:
    """Whether the job left ``done.json`` with the settings hash it would run with now: its records are reportable."""
    path = os.path.join(layout.job_dir(job), "done.json")
    if not os.path.exists(path):
        return False
    with open(path) as file:
        try:
            recorded = json.load(file).get("settings_hash")
        except json.JSONDecodeError:
            return False
    return recorded == settings_hash(job, layout.preset)


def is_done(job: Job, layout: Layout) -> bool:
    """
    A job is done when it has a current result (:func:`has_current_result`) and, for the jobs that make shared
    artifacts, the artifact is still there (results folders are committed without their large artifacts: a later run
    rebuilds those it needs).
    """
    if not has_current_result(job, layout):
        return False
    if job.kind == "dataset":
        return os.path.exists(layout.dataset_path(job.env_id, job.dataset))
    if job.kind == "ensemble":
        return os.path.exists(layout.ensemble_path(job.env_id, job.dataset, job.seed))
    if job.kind == "offline":
        artifact = "mopo.zip" if job.method == "mopo_mbpo" else "pool.zip"
        return os.path.exists(os.path.join(layout.offline_dir(job), artifact))
    return True


def job_settings(job: Job, preset: str) -> dict[str, Any]:
    """
    Everything a job's result depends on besides the code: the resolved hyper-parameters it reads (its method's keys
    of HiP3's preset with the job's overrides, and the method's own values), restricted to its stage.
    """
    if job.kind == "dataset":
        return {"kind": job.kind, "env_id": job.env_id, "dataset": job.dataset, "preset": preset}
    if job.kind == "ensemble":
        settings = preset_settings(job.env_id, preset, job.overrides)
        keys = ("ensemble_kwargs", "model_fit_kwargs")
        return {"kind": job.kind, "seed": job.seed, **{key: settings[key] for key in keys}}
    extra: dict[str, Any] = {}
    if job.method in ("sac", "mbpo"):
        extra["learning_starts"] = load_hyperparams("sac", job.env_id, preset=preset).get("learning_starts", 100)
    if job.method in ("mbpo", "mopo_mbpo") and job.kind == "online":
        # Module constants that act as hyper-parameters of these jobs.
        extra["rollout_schedule"] = MBPO_ROLLOUT_SCHEDULES[env_family(job.env_id)]
    if job.method == "mopo_mbpo":
        extra["mopo"] = MOPO_CONFIGS.get((env_family(job.env_id), job.dataset))
        extra["mopo_uncertainty"] = MOPO_UNCERTAINTY
        if job.kind == "online":
            extra["initial_rollout_states"] = INITIAL_ROLLOUT_STATES
    if job.method == "ls_pool":
        extra["penalties"] = load_hyperparams("ls_pool", job.env_id, preset=preset)["penalties"]
    revision = METHOD_REVISIONS[job.method]
    return {"revision": revision, "job": asdict(job), "settings": method_settings(job, preset), **extra}


def method_settings(job: Job, preset: str) -> dict[str, Any]:
    """The part of HiP3's preset (with the job's overrides) that ``job`` reads: its method's keys, for its stage."""
    settings = preset_settings(job.env_id, preset, job.overrides)
    keys = METHOD_SETTINGS[job.method]
    if keys is not None:
        settings = {key: settings[key] for key in keys}
    if job.kind == "offline":
        settings = {key: value for key, value in settings.items() if key not in ONLINE_ONLY_KEYS}
    return {key: value for key, value in settings.items() if key not in NEUTRAL_SETTINGS or value != NEUTRAL_SETTINGS[key]}


def settings_hash(job: Job, preset: str) -> str:
    """SHA-1 of :func:`job_settings` (stored in ``done.json``; the offline one also names the artifact folder)."""
    return hashlib.sha1(json.dumps(job_settings(job, preset), sort_keys=True, default=str).encode()).hexdigest()


def preset_settings(env_id: str, preset: str, overrides: Iterable[tuple[str, Any]] = ()) -> dict[str, Any]:
    """HiP3's preset hyper-parameters for ``env_id``: the budget every method is given."""
    # Overrides are read like the YAML's values (a `*_kwargs` string becomes its dict), so jobs stay hashable.
    settings = load_hyperparams("hip3", env_id, preset=preset, overrides=dict(overrides))
    settings.pop("policy", None)
    if "n_reference_vectors" in dict(overrides):
        # Table 9: the offline budget is fixed and split evenly over the reference vectors.
        default_n = load_hyperparams("hip3", env_id, preset=preset)["n_reference_vectors"]
        settings["n_global_blocks"] = max(1, round(settings["n_global_blocks"] * default_n / settings["n_reference_vectors"]))
    return settings


def offline_updates(settings: dict[str, Any]) -> int:
    """HiP3's offline gradient updates, n (Tg + 2 Tl) Te: the budget of every offline stage."""
    per_vector = settings["n_global_blocks"] + 2 * settings["n_local_blocks"]
    return settings["n_reference_vectors"] * per_vector * settings["block_steps"]


def budget(settings: dict[str, Any]) -> dict[str, int]:
    """The real budgets of a preset: offline gradient updates, online env steps, updates per env step."""
    return {
        "offline_updates": offline_updates(settings),
        "online_steps": settings["n_timesteps"],
        "updates_per_step": settings["gradient_steps"],
    }


# ====================================================================== what a job does


def _sac_kwargs(settings: dict[str, Any], seed: int) -> dict[str, Any]:
    return {
        "learning_rate": settings["learning_rate"],
        "batch_size": settings["batch_size"],
        "gamma": settings["gamma"],
        "tau": settings["tau"],
        "policy_kwargs": settings["policy_kwargs"],
        "seed": seed,
        "device": "cpu",
    }


def _hip3(job: Job, layout: Layout, preset: str) -> HiP3:
    settings = preset_settings(job.env_id, preset, job.overrides)  # all of it: HiP3 and the LS pool read every key
    settings.pop("n_timesteps")
    run_dir = layout.offline_dir(job)
    os.makedirs(os.path.join(run_dir, "model"), exist_ok=True)
    shared_model = os.path.join(run_dir, "model", "ensemble.pt")
    if not os.path.exists(shared_model):
        # Atomically: an interrupted copy must not leave a truncated model that every later run would load.
        with atomic_path(shared_model) as tmp:
            shutil.copyfile(layout.ensemble_path(job.env_id, job.dataset, job.seed), tmp)
    common: dict[str, Any] = {"run_dir": run_dir, "n_jobs": 1, "seed": job.seed, "device": "cpu", "verbose": 0}
    if job.method == "ls_pool":
        # As many penalties as HiP3 has reference vectors in this preset: the same offline budget.
        penalties = load_hyperparams("ls_pool", job.env_id, preset=preset)["penalties"][: settings["n_reference_vectors"]]
        settings.pop("n_reference_vectors")
        return LinearScalarizationPool(job.env_id, penalties=penalties, **common, **settings)
    return HiP3(job.env_id, **common, **settings)


def run_dataset_job(job: Job, layout: Layout, preset: str) -> None:
    sizes = {"smoke": 2_000, "mini": 100_000, "paper": 1_000_000}
    size = None if job.dataset == "medium-replay" else sizes[preset]
    cache = os.path.join(layout.root, "datasets", "cache")
    make_dataset(job.env_id, job.dataset, size, seed=0, cache_dir=cache).save(layout.dataset_path(job.env_id, job.dataset))


def run_ensemble_job(job: Job, layout: Layout, preset: str) -> None:
    settings = preset_settings(job.env_id, preset)
    dataset = load_dataset(layout.dataset_path(job.env_id, job.dataset), env_id=job.env_id)
    env = gym.make(job.env_id)
    assert isinstance(env.observation_space, gym.spaces.Box) and isinstance(env.action_space, gym.spaces.Box)
    ensemble = ProbabilisticEnsemble(
        env.observation_space, env.action_space, seed=job.seed, device="cpu", **settings["ensemble_kwargs"]
    )
    ensemble.fit(dataset, **settings["model_fit_kwargs"])
    ensemble.save(layout.ensemble_path(job.env_id, job.dataset, job.seed))


def run_offline_job(job: Job, layout: Layout, preset: str) -> list[dict[str, Any]] | None:
    """The offline stage; a pool's job returns its :func:`~sb3_hip3.hip3.diagnostics.pool_table` (``pools.csv``)."""
    dataset = load_dataset(layout.dataset_path(job.env_id, job.dataset), env_id=job.env_id)
    if job.method in ("hip3", "ls_pool"):
        hip3 = _hip3(job, layout, preset).learn_offline(dataset)
        assert hip3.pool is not None
        seed = evaluation_seed(job.seed)
        return pool_table(hip3.pool, job.env_id, n_episodes=POOL_EPISODES, seed=seed, algorithm=hip3.pool_algorithm)
    # MOPO: SAC on the penalized model env for the same number of offline updates as HiP3.
    settings = method_settings(job, preset)
    key = (env_family(job.env_id), job.dataset)
    if key not in MOPO_CONFIGS:
        raise ValueError(f"MOPO has no (horizon, penalty) for {key}: known are {sorted(MOPO_CONFIGS)}")
    horizon, penalty = MOPO_CONFIGS[key]
    ensemble = ProbabilisticEnsemble.load(layout.ensemble_path(job.env_id, job.dataset, job.seed), device="cpu")
    # The shared model, read with the uncertainty MOPO's lambdas were tuned for (the fit does not depend on it).
    ensemble.uncertainty = MOPO_UNCERTAINTY
    n_envs = settings["offline_rollout_batch_size"]
    model_env = ModelEnvVecEnv(
        ensemble, dataset.observations, env_id=job.env_id, horizon=horizon, n_envs=n_envs, seed=job.seed
    )
    # HiP3's offline budget, so HiP3's offline Polyak coefficient (the same ratio to Table 6's budget).
    sac_kwargs = {**_sac_kwargs(settings, job.seed), "tau": settings["offline_tau"]}
    mopo = MOPO("MlpPolicy", model_env, penalty_coef=penalty, **sac_kwargs)
    mopo.set_logger(configure(os.path.join(layout.offline_dir(job), "logs"), ["csv"]))
    # One log row per 1,000 updates rather than SB3's one per 4 (very short) model episodes.
    mopo.learn(offline_updates(settings) * n_envs, log_interval=max(1, 4_000 // horizon))
    _atomic_save(mopo, os.path.join(layout.offline_dir(job), "mopo.zip"))
    return None


def run_online_job(job: Job, layout: Layout, preset: str) -> list[dict[str, Any]]:
    settings = method_settings(job, preset)
    task_env = job.env_id if job.task == "same" else novel_env_id(job.env_id)
    log_dir = os.path.join(layout.job_dir(job), "logs")
    if job.method in ("hip3", "ls_pool"):
        hip3 = _hip3(job, layout, preset)
        hip3.learn_offline(load_dataset(layout.dataset_path(job.env_id, job.dataset), env_id=job.env_id))
        hip3.finetune(task_env, settings["n_timesteps"], log_dir=log_dir)
        return hip3.evaluations
    if job.method in PEER_METHODS:
        return run_d3rlpy(
            job.method.removeprefix("d3rlpy_"),
            layout.dataset_path(job.env_id, job.dataset),
            job.env_id,
            task_env,
            offline_steps=offline_updates(settings),
            online_steps=settings["n_timesteps"],
            eval_freq=settings["eval_freq"],
            n_eval_episodes=settings["n_eval_episodes"],
            seed=job.seed,
            out_csv=os.path.join(layout.job_dir(job), "evaluations.csv"),
            updates_per_step=settings["gradient_steps"],
            hidden_sizes=settings["policy_kwargs"]["net_arch"],
        )
    env = Monitor(gym.make(task_env))
    sac_kwargs = {**_sac_kwargs(settings, job.seed), "gradient_steps": settings["gradient_steps"]}
    warmup = load_hyperparams("sac", job.env_id, preset=preset).get("learning_starts", 100)
    if job.method == "sac":
        model: SAC = SAC("MlpPolicy", env, learning_starts=warmup, **sac_kwargs)
    else:
        mbpo_kwargs = {
            "env_id": job.env_id,
            "ensemble_kwargs": settings["ensemble_kwargs"],
            "model_train_freq": settings["model_train_freq"],
            "rollout_schedule": MBPO_ROLLOUT_SCHEDULES[env_family(job.env_id)],
            "rollout_batch_size": settings["online_rollout_batch_size"],
            "model_retain_epochs": settings["model_retain_epochs"],
            "real_ratio": settings["real_ratio"],
            "model_fit_kwargs": settings["model_fit_kwargs"],
            **sac_kwargs,
        }
        if job.method == "mbpo":
            model = MBPO("MlpPolicy", env, learning_starts=warmup, **mbpo_kwargs)
        else:
            offline_job = Job("offline", "mopo_mbpo", job.env_id, job.dataset, job.seed)
            mopo = MOPO.load(os.path.join(layout.offline_dir(offline_job), "mopo.zip"), device="cpu")
            ensemble = ProbabilisticEnsemble.load(layout.ensemble_path(job.env_id, job.dataset, job.seed), device="cpu")
            model = MBPO.from_offline(mopo, env, ensemble, learning_starts=0, **mbpo_kwargs)
    model.set_logger(configure(log_dir, ["csv"]))
    evaluation = EvaluationCallback(
        Monitor(gym.make(task_env)),
        job.env_id,
        settings["eval_freq"],
        settings["n_eval_episodes"],
        eval_seed=evaluation_seed(job.seed),
        switch_steps=SWITCH_STEPS if job.method == "mopo_mbpo" else (),
    )
    model.learn(settings["n_timesteps"], callback=evaluation)
    return evaluation.records


def _atomic_save(model: SAC, path: str) -> None:
    with atomic_path(path, suffix=".zip") as tmp:
        model.save(tmp)


def _write_json(path: str, content: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(content, indent=2))


def finished_twin(job: Job, layout: Layout) -> tuple[Job, str] | None:
    """
    A finished online job that computed what ``job`` would, and where its folder is, if any: for a
    :data:`DATASET_FREE_METHODS` method the same job of another dataset; for HiP3 the job of the grid or of an
    ablation variant of :meth:`Layout.sibling_roots` whose settings are ``job``'s (measured: the mini K ablation's
    ``K=3`` reproduced the grid's HiP3 runs bit for bit).
    """
    if job.kind != "online":
        return None
    if job.method in DATASET_FREE_METHODS:
        twins = (replace(job, dataset=kind) for kind in DATASET_KINDS if kind != job.dataset)
        twin = next((twin for twin in twins if is_done(twin, layout)), None)
        if twin is not None:
            return twin, layout.job_dir(twin)
    if job.method != "hip3":
        return None
    computes = _without_identity(job_settings(job, layout.preset))
    for root, ablation in layout.sibling_roots():
        sibling = Layout(root, layout.data_dir, layout.preset)
        named = {"": {}} if ablation is None else ABLATIONS[ablation]
        for variant, overrides in named.items():
            twin = replace(job, variant=variant, overrides=tuple(sorted(overrides.items())))
            if _without_identity(job_settings(twin, layout.preset)) == computes and is_done(twin, sibling):
                return twin, sibling.job_dir(twin)
    return None


def _without_identity(settings: dict[str, Any]) -> dict[str, Any]:
    """A job's settings less its name (the variant's label and overrides): what it computes."""
    return {key: value for key, value in settings.items() if key != "job"}


def execute(job: Job, layout: Layout, preset: str) -> str:
    """Run one job in this process (one torch thread), its output in ``<job_dir>/log.txt``; returns its name."""
    th.set_num_threads(1)
    job_dir = layout.job_dir(job)
    os.makedirs(job_dir, exist_ok=True)
    # The settings this job runs with, read before it starts: a YAML edited meanwhile must not relabel its result.
    expected_hash = settings_hash(job, preset)
    found = finished_twin(job, layout)
    if found is not None:
        twin, twin_dir = found
        with open(os.path.join(twin_dir, "done.json")) as file:
            result = json.load(file)
        # A twin of this grid by its name, one of the preset's grid by its folder under the results root.
        local = twin_dir == layout.job_dir(twin)
        source = result.get("same_as", twin.name if local else os.path.relpath(twin_dir, os.path.dirname(layout.root)))
        with open(os.path.join(job_dir, "log.txt"), "a") as log:
            log.write(f"== {job.name}: the same settings as {source}, whose result is copied\n")
        # No compute was spent here: the run's time stays with the job that ran it.
        result.update(job=asdict(job), settings_hash=expected_hash, same_as=source, wall_s=0.0)
        _write_json(os.path.join(job_dir, "done.json"), result)
        return job.name
    start = time.perf_counter()
    with open(os.path.join(job_dir, "log.txt"), "a") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        print(f"== {job.name} started {time.strftime('%Y-%m-%d %H:%M:%S')}")
        try:
            runner = {"dataset": run_dataset_job, "ensemble": run_ensemble_job, "offline": run_offline_job}.get(job.kind)
            records = run_online_job(job, layout, preset) if runner is None else runner(job, layout, preset)
        except Exception:
            traceback.print_exc()
            raise
    result = {
        "job": asdict(job),
        "settings_hash": expected_hash,
        "wall_s": time.perf_counter() - start,
        "records": records or [],
    }
    _write_json(os.path.join(job_dir, "done.json"), result)
    return job.name


# ====================================================================== the plan


def plan(
    preset: str,
    cells: Sequence[tuple[str, str]],
    tasks: Sequence[str],
    seeds: Sequence[int],
    methods: Sequence[str],
    ablation: str | None,
    layout: Layout,
    variant_names: Sequence[str] | None = None,
) -> list[list[Job]]:
    """
    The jobs in dependency stages: datasets, ensembles, offline stages, online runs, and last the copies (the jobs of
    :data:`DATASET_FREE_METHODS` whose twin in an earlier cell runs in the online stage). Each stage is parallel.

    :param variant_names: the ablation's variants to run (default: all of them).
    """
    variants: list[tuple[str, str, dict[str, Any]]] = [(method, "", {}) for method in methods]
    if ablation is not None:
        chosen = ablation_variants(ablation, variant_names)
        variants = [("hip3", name, overrides) for name, overrides in chosen.items()]
    datasets, ensembles, offline, online, copies = [], [], [], [], []
    computed: set[tuple[Any, ...]] = set()
    needs_data = any(method not in DATASET_FREE_METHODS for method, _, _ in variants)
    needs_model = any(method not in (*DATASET_FREE_METHODS, *PEER_METHODS) for method, _, _ in variants)
    for env_id, kind in cells:
        if needs_data and not os.path.exists(layout.dataset_path(env_id, kind)):
            datasets.append(Job("dataset", "", env_id, kind, 0))
        for seed in seeds:
            if needs_model:
                ensembles.append(Job("ensemble", "", env_id, kind, seed))
            offline_keys = set()
            for method, variant, overrides in variants:
                overrides_tuple = tuple(sorted(overrides.items()))
                if method in ("hip3", "ls_pool", "mopo_mbpo"):
                    candidate = Job("offline", method, env_id, kind, seed, variant=variant, overrides=overrides_tuple)
                    key = layout.offline_dir(candidate)
                    if key not in offline_keys:
                        offline_keys.add(key)
                        offline.append(candidate)
                for task in tasks:
                    job = Job("online", method, env_id, kind, seed, task, variant, overrides_tuple)
                    twin_key = (method, env_id, seed, task, variant, overrides_tuple)
                    if method in DATASET_FREE_METHODS and twin_key in computed:
                        copies.append(job)
                    else:
                        computed.add(twin_key)
                        online.append(job)
    return [stage for stage in (datasets, ensembles, offline, online, copies) if stage]


def ablation_variants(ablation: str, names: Sequence[str] | None = None) -> dict[str, dict[str, Any]]:
    """The variants of ``ablation`` named in ``names`` (all of them for ``None``), in the ablation's order."""
    variants = ABLATIONS[ablation]
    if names is None:
        return dict(variants)
    unknown = sorted(set(names) - set(variants))
    if unknown:
        raise ValueError(f"Ablation {ablation!r} has no variant {unknown}: its variants are {list(variants)}")
    return {name: overrides for name, overrides in variants.items() if name in names}


def check_ablation(
    ablation: str, cells: Sequence[tuple[str, str]], preset: str, variant_names: Sequence[str] | None = None
) -> None:
    """
    Build every variant's HiP3 for each env of ``cells`` (cheap: no training), so a variant the preset cannot run
    (K = 10 from a 4-policy `smoke` pool, say) is refused before any job starts, not after the offline stage.
    """
    problems = []
    # A run_dir of its own, or every HiP3 built here would leave an empty temporary folder behind.
    with tempfile.TemporaryDirectory(prefix="hip3-check-") as run_dir:
        for env_id in sorted({env_id for env_id, _ in cells}):
            for name, overrides in ablation_variants(ablation, variant_names).items():
                settings = preset_settings(env_id, preset, tuple(sorted(overrides.items())))
                settings.pop("n_timesteps")
                try:
                    HiP3(env_id, run_dir=run_dir, **settings)
                except ValueError as error:
                    problems.append(f"{name} on {env_id}: {error}")
                if ablation == "bandit" and settings["n_online_policies"] == 1:
                    problems.append(f"{name} on {env_id}: one online policy leaves the bandit nothing to choose")
    if problems:
        raise ValueError(f"Ablation {ablation!r} cannot run at preset {preset!r}:\n" + "\n".join(problems))


def run_benchmark(
    preset: str = "mini",
    out_dir: str = "benchmarks/results",
    data_dir: str | None = None,
    cells: Sequence[tuple[str, str]] = TRACKED_CELLS,
    tasks: Sequence[str] = TASKS,
    seeds: Sequence[int] = (0, 1, 2),
    methods: Sequence[str] = DEFAULT_METHODS,
    ablation: str | None = None,
    jobs: int = 2,
    progress_bar: bool = True,
    command: str | None = None,
    variants: Sequence[str] | None = None,
) -> pd.DataFrame:
    """
    Run (or resume) the benchmark and write ``runs.csv``, ``REPORT.md`` and the curves under ``<out_dir>/<preset>``.

    :param command: the command line to quote in the report.
    :param variants: with ``ablation``, the variants to run (default: all); the report covers every finished one.
    :return: the runs table (one row per evaluation of every finished online job).
    """
    unknown = set(methods) - set(METHODS)
    if unknown:
        raise ValueError(f"Unknown methods {sorted(unknown)}: expected some of {', '.join(METHODS)}")
    if ablation is not None and ablation not in ABLATIONS:
        raise ValueError(f"Unknown ablation {ablation!r}: expected one of {', '.join(ABLATIONS)}")
    if variants is not None and ablation is None:
        raise ValueError("variants selects among an ablation's variants: give the ablation too")
    if ablation is not None:
        check_ablation(ablation, cells, preset, variants)
    root = os.path.join(out_dir, preset if ablation is None else f"{preset}-ablation-{ablation}")
    layout = Layout(root, data_dir, preset, results_root=out_dir)
    if any(method in PEER_METHODS for method in methods):
        # Built once here (minutes, a download), not inside the first peer job.
        ensure_d3rlpy_venv()
    stages = plan(preset, cells, tasks, seeds, methods, ablation, layout, variants)
    todo = [[job for job in stage if not is_done(job, layout)] for stage in stages]
    bar = tqdm(total=sum(len(stage) for stage in stages), desc="benchmark jobs", unit="job", disable=not progress_bar)
    bar.update(sum(len(stage) for stage in stages) - sum(len(stage) for stage in todo))
    failures: list[str] = []
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=context) as executor:
        for stage in todo:
            futures: dict[Future, Job] = {executor.submit(execute, job, layout, preset): job for job in stage}
            pending = set(futures)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    bar.update(1)
                    if future.exception() is not None:
                        failures.append(
                            f"{futures[future].name}: {future.exception()!r} (see {layout.job_dir(futures[future])}/log.txt)"
                        )
            if failures:
                break
    bar.close()
    runs = collect_runs(layout)
    write_report(layout, runs, preset, ablation, command, pools=collect_pools(layout), switch=collect_switch(layout))
    if failures:
        raise RuntimeError("Benchmark jobs failed:\n" + "\n".join(failures))
    return runs


# ====================================================================== results


def _finished_results(layout: Layout, kind: str) -> Iterator[dict[str, Any]]:
    """The ``done.json`` of every finished job of ``kind`` run with this checkout's settings, by job name."""
    jobs_dir = os.path.join(layout.root, "jobs")
    for name in sorted(os.listdir(jobs_dir)) if os.path.isdir(jobs_dir) else []:
        done = os.path.join(jobs_dir, name, "done.json")
        if not os.path.exists(done):
            continue
        with open(done) as file:
            result = json.load(file)
        job = result["job"]
        # Results of other settings (an older revision, an edited YAML) stay on disk but out of the report; an
        # offline job's records (its pool table) stay reportable when its artifact was not committed.
        overrides = tuple((key, value) for key, value in job["overrides"])
        if job["kind"] == kind and has_current_result(Job(**{**job, "overrides": overrides}), layout):
            yield result


def _write_csv(layout: Layout, table: pd.DataFrame, name: str) -> None:
    os.makedirs(layout.root, exist_ok=True)
    with atomic_path(os.path.join(layout.root, name)) as tmp:
        table.to_csv(tmp, index=False)


def collect_pools(layout: Layout) -> pd.DataFrame:
    """
    One row per pool policy of every finished HiP3 / LS-pool offline job, written to ``pools.csv``; an ablation
    variant's pool is labelled ``method[variant]``, as in ``switch.csv``.
    """
    rows = []
    for result in _finished_results(layout, "offline"):
        job = result["job"]
        method = job["method"] if not job["variant"] else f"{job['method']}[{job['variant']}]"
        for record in result["records"]:
            rows.append({"method": method, "env": job["env_id"], "dataset": job["dataset"], "seed": job["seed"], **record})
    pools = pd.DataFrame(rows, columns=["method", "env", "dataset", "seed", *POOL_COLUMNS])
    _write_csv(layout, pools, "pools.csv")
    return pools


def collect_switch(layout: Layout) -> pd.DataFrame:
    """
    ``switch.csv``: the score of every fine-tuned method at the switch (learner step 0, before any update) and at the
    :data:`~sb3_hip3.common.evaluation.SWITCH_STEPS` after it; ``online_steps`` counts from the switch (HiP3's top-K
    rollouts, which update nothing, come before it).
    """
    rows = []
    points = {0, *SWITCH_STEPS}
    for result in _finished_results(layout, "online"):
        job = result["job"]
        if job["method"] not in SWITCH_METHODS:
            continue
        method = job["method"] if not job["variant"] else f"{job['method']}[{job['variant']}]"
        for record in result["records"]:
            if record.get("learner_steps") in points:
                cell = {key: job[key] for key in ("dataset", "task", "seed")}
                rows.append({"method": method, "env": job["env_id"], **cell, "online_steps": record["learner_steps"],
                             "normalized_score": record["normalized_score"]})  # fmt: skip
    switch = pd.DataFrame(rows, columns=list(SWITCH_COLUMNS))
    _write_csv(layout, switch, "switch.csv")
    return switch


def pool_summary(pools: pd.DataFrame) -> pd.DataFrame:
    """
    Per pool (method, env, dataset, seed): its size, the Spearman correlation of J_r with v1 (do the reference vectors
    steer?), the range of real returns (do the policies differ?) and the critics' ``Q_r(s0)`` over the real
    discounted return (are they right at the switch? 1 is exact).
    """
    rows = []
    for (method, env, dataset, seed), pool in pools.groupby(["method", "env", "dataset", "seed"]):
        rows.append(
            {
                "method": method, "env": env, "dataset": dataset, "seed": seed, "policies": len(pool),
                "spearman(v1, J_r)": round(float(pool["v1"].corr(pool["J_r"], method="spearman")), 2),
                "real return min": round(float(pool["real_return"].min()), 1),
                "real return max": round(float(pool["real_return"].max()), 1),
                "Q_r(s0) / discounted return": round(float((pool["q_r_s0"] / pool["discounted_return"]).median()), 2),
            }
        )  # fmt: skip
    return pd.DataFrame(rows)


def switch_summary(switch: pd.DataFrame) -> pd.DataFrame:
    """Mean normalized score over seeds at each step after the switch, and its lowest share of the step-0 score."""
    table = switch.pivot_table(
        index=["method", "env", "dataset", "task"], columns="online_steps", values="normalized_score", aggfunc="mean"
    )
    start = table[0] if 0 in table.columns else np.nan
    table["lowest / step 0"] = (table.drop(columns=[0], errors="ignore").min(axis=1) / start).round(2)
    return table.round(1).reset_index()


def collect_runs(layout: Layout) -> pd.DataFrame:
    """Every evaluation of every finished online job, written to ``runs.csv`` (atomically)."""
    rows = []
    for result in _finished_results(layout, "online"):
        job = result["job"]
        method = job["method"] if not job["variant"] else f"{job['method']}[{job['variant']}]"
        for record in result["records"]:
            rows.append(
                {
                    "method": method,
                    "env": job["env_id"],
                    "dataset": job["dataset"],
                    "task": job["task"],
                    "seed": job["seed"],
                    "online_steps": record["online_steps"],
                    "normalized_score": record["normalized_score"],
                    "return": record["return"],
                    "wall_s": result["wall_s"],
                }
            )
    runs = pd.DataFrame(rows, columns=list(RUN_COLUMNS))
    _write_csv(layout, runs, "runs.csv")
    return runs


def summary_table(runs: pd.DataFrame, last: int = 1) -> pd.DataFrame:
    """
    Normalized score per (env, dataset, task) x method over seeds: mean, sample std and number of seeds.

    :param last: each seed's score is the mean of its last ``last`` evaluations (1: the final score, as the paper).
    """
    keys = ["method", "env", "dataset", "task", "seed"]
    per_seed = runs.sort_values("online_steps").groupby(keys).tail(last).groupby(keys)["normalized_score"].mean()
    grouped = per_seed.reset_index().groupby(["env", "dataset", "task", "method"])["normalized_score"]
    return grouped.agg(["mean", "std", "count"]).reset_index()


def _markdown_table(table: pd.DataFrame) -> list[str]:
    """One row per cell, one column per method, ``mean ± std (n)``, the best mean of the row in bold."""
    methods = sorted(table["method"].unique())
    lines = ["| env | dataset | task | " + " | ".join(methods) + " |", "|---|---|---|" + "---|" * len(methods)]
    for (env, dataset, task), cell in table.groupby(["env", "dataset", "task"]):
        best = cell["mean"].max()
        entries = []
        for method in methods:
            row = cell[cell["method"] == method]
            if row.empty:
                entries.append("-")
                continue
            text = _mean_std(row.iloc[0])
            entries.append(f"**{text}**" if row["mean"].iloc[0] == best and len(cell) > 1 else text)
        lines.append(f"| {env} | {dataset} | {task} | " + " | ".join(entries) + " |")
    return lines


def _plain_table(table: pd.DataFrame) -> list[str]:
    """A data frame as a markdown table, values as they are."""
    lines = ["| " + " | ".join(str(column) for column in table.columns) + " |", "|" + "---|" * len(table.columns)]
    return lines + ["| " + " | ".join(str(value) for value in row) + " |" for row in table.itertuples(index=False)]


def _mean_std(row: pd.Series) -> str:
    """``mean ± std (n=k)``; a single seed has no spread to show."""
    spread = "n/a" if row["count"] < 2 or np.isnan(row["std"]) else f"{row['std']:.1f}"
    return f"{row['mean']:.1f} ± {spread} (n={int(row['count'])})"


def hip3_standing(table: pd.DataFrame, method: str = "hip3") -> list[str]:
    """
    Plain sentences: in which cells ``method`` has the best mean score, by how much it wins or loses against the best
    other method, and whether that margin is larger than the seeds' spread (sample std of both, added).
    """
    lines = [f"## Where {method} wins and where it loses", ""]
    cells = list(table.groupby(["env", "dataset", "task"]))
    wins = clear = 0
    for (env, dataset, task), cell in cells:
        ours, others = cell[cell["method"] == method], cell[cell["method"] != method]
        if ours.empty or others.empty:
            continue
        mine, best_other = ours.iloc[0], others.loc[others["mean"].idxmax()]
        margin = float(mine["mean"] - best_other["mean"])
        spread = float(np.nan_to_num(mine["std"]) + np.nan_to_num(best_other["std"]))
        resolved = min(mine["count"], best_other["count"]) >= 2 and abs(margin) > spread
        wins += margin > 0
        clear += resolved and margin > 0
        verdict = "wins" if margin > 0 else "loses"
        if resolved:
            caveat = ""
        elif min(mine["count"], best_other["count"]) < 2:
            caveat = "; one seed, not a clear result"
        else:
            caveat = "; within the seeds' spread, not a clear result"
        lines.append(
            f"- {env} {dataset}, {task} task: {method} {verdict} ({_mean_std(mine)} vs {best_other['method']} "
            f"{_mean_std(best_other)}, {margin:+.1f} points{caveat})."
        )
    lines.insert(2, f"{method} has the best mean in {wins} of {len(cells)} cells, by more than the seeds' spread in {clear}.")
    lines.insert(3, "")
    return lines


def default_variant(ablation: str, env_id: str, preset: str) -> str:
    """The variant of ``ablation`` that is HiP3 as the preset configures it (its overrides are the preset's values)."""
    settings = preset_settings(env_id, preset)
    for name, overrides in ABLATIONS[ablation].items():
        if all(settings.get(key) == value for key, value in overrides.items()):
            return name
    return next(iter(ABLATIONS[ablation]))


def write_report(
    layout: Layout,
    runs: pd.DataFrame,
    preset: str,
    ablation: str | None,
    command: str | None = None,
    pools: pd.DataFrame | None = None,
    switch: pd.DataFrame | None = None,
) -> None:
    """
    ``REPORT.md`` with the summary table (best mean per row in bold), the pools' and the switch's summaries, the
    budgets, and a learning-curve PNG per cell.
    """
    lines = [f"# Benchmark: preset `{preset}`" + (f", ablation `{ablation}`" if ablation else ""), ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    methods = [] if runs.empty else sorted({label.split("[")[0] for label in runs["method"].unique()})
    revisions = ", ".join(f"{method} {METHOD_REVISIONS[method]}" for method in methods) or "none"
    lines += [
        "Final D4RL normalized score (mean ± sample std over seeds, n = seeds finished); best mean per row in bold. "
        "Every run below was made with the settings of this checkout (each job's `done.json` holds the hash of the "
        f"settings it read and of its method's code revision; runs of other settings are left out). Code revisions: "
        f"{revisions}.",
        "",
    ]
    if runs.empty:
        lines.append("No finished online job yet.")
    else:
        table = summary_table(runs)
        lines += _markdown_table(table)
        # An ablation weighs HiP3 as the preset configures it against its variants.
        focus = "hip3" if ablation is None else f"hip3[{default_variant(ablation, runs['env'].iloc[0], preset)}]"
        lines += ["", *hip3_standing(table, focus)]
        # One evaluation of a few episodes is noisy (a Hopper policy that falls once scores near zero): the same
        # comparison on each seed's last three evaluations.
        lines += ["", "## The same on the mean of each seed's last three evaluations", ""]
        lines += _markdown_table(summary_table(runs, last=3))
        lines += ["", *hip3_standing(summary_table(runs, last=3), focus)[2:]]
        _plot_curves(layout, runs)
    if pools is not None and not pools.empty:
        lines += ["", "## The pools at the switch (`pools.csv`)", ""]
        lines += _plain_table(pool_summary(pools))
    if switch is not None and not switch.empty:
        lines += ["", "## The first online steps (`switch.csv`: mean normalized score over seeds, steps after the switch)", ""]
        lines += _plain_table(switch_summary(switch))
    env_id = runs["env"].iloc[0] if not runs.empty else "Hopper-v4"
    preset_budget, paper_budget = budget(preset_settings(env_id, preset)), budget(preset_settings(env_id, "paper"))
    rows = (
        ("offline gradient updates (HiP3: n (Tg + 2 Tl) Te; MOPO and the LS pool the same)", "offline_updates"),
        ("online env steps (top-K rollouts included)", "online_steps"),
        ("updates per env step", "updates_per_step"),
    )
    lines += ["", "## Budgets (every method the same)", "", f"| | `{preset}` | Table 6 (`paper`) |", "|---|---|---|"]
    lines += [f"| {label} | {preset_budget[key]:,} | {paper_budget[key]:,} |" for label, key in rows]
    lines.append("")
    with atomic_path(os.path.join(layout.root, "REPORT.md")) as tmp:
        tmp.write_text("\n".join(lines) + "\n")


def _plot_curves(layout: Layout, runs: pd.DataFrame) -> None:
    from sb3_hip3.plots import plot_learning_curves

    for (env, dataset, task), cell in runs.groupby(["env", "dataset", "task"]):
        curves = {method: frame[["seed", "online_steps", "normalized_score"]] for method, frame in cell.groupby("method")}
        path = os.path.join(layout.root, "curves", f"{env_family(env)}-{dataset}-{task}.png")
        os.makedirs(os.path.dirname(path), exist_ok=True)
        plot_learning_curves(curves, path, title=f"{env} {dataset}, {task} task")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sb3_hip3.benchmark", description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", choices=PRESETS, default="mini")
    parser.add_argument("--data-dir", default=None, help="folder of ready <family>-<kind>.npz datasets")
    parser.add_argument("--out", default="benchmarks/results", help="results root (default: %(default)s)")
    parser.add_argument("--only", nargs="+", default=None, help="cells as <family>-<kind>, e.g. hopper-random walker2d-medium")
    parser.add_argument("--tasks", nargs="+", choices=TASKS, default=list(TASKS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(DEFAULT_METHODS))
    parser.add_argument("--ablation", choices=sorted(ABLATIONS), default=None)
    parser.add_argument("--variants", nargs="+", default=None, help="with --ablation: its variants to run, e.g. K=1 K=3")
    parser.add_argument("--jobs", type=int, default=2, help="parallel processes (one torch thread each)")
    args = parser.parse_args(argv)
    cells = list(TRACKED_CELLS)
    if args.only:
        cells = []
        for name in args.only:
            family, _, kind = name.partition("-")
            if family not in FAMILY_ENV_IDS or kind not in DATASET_KINDS:
                parser.error(f"unknown cell {name!r}: expected <{'|'.join(FAMILY_ENV_IDS)}>-<{'|'.join(DATASET_KINDS)}>")
            cells.append((FAMILY_ENV_IDS[family], kind))
    command = "python -m sb3_hip3.benchmark " + " ".join(sys.argv[1:] if argv is None else argv)
    runs = run_benchmark(
        args.preset,
        args.out,
        args.data_dir,
        cells,
        args.tasks,
        args.seeds,
        args.methods,
        args.ablation,
        args.jobs,
        command=command,
        variants=args.variants,
    )
    print(summary_table(runs).to_string(index=False) if not runs.empty else "No finished online job.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
