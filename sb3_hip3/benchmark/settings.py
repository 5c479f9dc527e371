"""
What a job's result depends on besides the code: the hyper-parameters it reads and its method's code revision, and
their hash (a finished job is never rerun while its hash stays the same).
"""

import hashlib
import json
from collections.abc import Iterable
from dataclasses import asdict
from typing import Any

from sb3_hip3.baselines import MOPO_CONFIGS
from sb3_hip3.baselines.mbpo import MBPO_ROLLOUT_SCHEDULES
from sb3_hip3.baselines.mopo import MOPO_UNCERTAINTY
from sb3_hip3.benchmark.protocol import Job
from sb3_hip3.common.families import env_family
from sb3_hip3.dynamics.dyna import INITIAL_ROLLOUT_STATES
from sb3_hip3.hip3.hip3 import ONLINE_ARGUMENTS
from sb3_hip3.hyperparameters import load_hyperparams

#: Part of the settings hash of each method's offline and online jobs: raised when a code change alters what that
#: method computes, so that its finished results are recomputed rather than reported next to new ones. A change in
#: code several methods run raises each of them: the Dyna engine (hip3, ls_pool, mbpo, mopo_mbpo), the evaluation
#: (``EvaluationCallback``, ``evaluation_seed``: all of them).
METHOD_REVISIONS = {"hip3": 3, "ls_pool": 3, "sac": 2, "mbpo": 2, "mopo_mbpo": 3, "d3rlpy_calql": 2, "d3rlpy_iql": 2}
#: Raised instead when a change alters only a method's online stage: its online jobs rerun, its finished offline
#: pools (the long part of a HiP3 run) stay current. 0 is left out of the hash (the results made before it existed).
ONLINE_REVISIONS = {"hip3": 2, "ls_pool": 2, "mopo_mbpo": 0}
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
#: HiP3 settings that change only the online stage (HiP3's own :data:`~sb3_hip3.hip3.hip3.ONLINE_ARGUMENTS` and the
#: online budget): variants differing in these share one offline pool.
ONLINE_ONLY_KEYS = ONLINE_ARGUMENTS | {"n_timesteps"}
#: Opt-in HiP3 settings at the value that leaves Algorithm 1 as it was before the option existed. A job's settings leave
#: them out, so adding such an option keeps the results made without it (the code path is the same; a change of that
#: path bumps the method's revision instead).
NEUTRAL_SETTINGS: dict[str, Any] = {
    "online_objective": "reward",
    "uncertainty_brake": 0.0,
    "anchor_coef": 0.0,
    "behaviour_anchor": 0.0,
    "conservative_coef": 0.0,
    "anchor_steps": None,
    "keep_pool_policies": False,
    "bandit_horizon": 1,
    "warm_start_bandit": False,
    "deployment_test_every": 0,
    "deployment_window": 10,
    "deployment_choice": "bandit",
    "topk_finalists": 0,
    "topk_finalist_episodes": 2,
    "bc_steps": 0,
    "shared_start_blocks": 0,
    "snapshot_averaging": 0.0,
    "pool_trainer": "process",
    "critic_init": "zero",
    "offline_ent_coef_learning_rate": None,
}

#: Raised when a change alters what an opt-in setting computes away from its neutral value: the jobs that set it
#: rerun, those that leave it neutral keep their results. keep_pool_policies 1: kept policies act deterministically,
#: a pair test per policy chooses kept or copy; 2: fine-tuning acts with the copies, deployment picks the side on
#: held-choice returns; 3: on episode returns (:class:`~sb3_hip3.common.bandits.PolicyExpansionBandit`).
SETTING_REVISIONS: dict[str, int] = {"keep_pool_policies": 3}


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
    if job.kind == "online" and ONLINE_REVISIONS.get(job.method, 0):
        extra["online_revision"] = ONLINE_REVISIONS[job.method]
    settings = method_settings(job, preset)
    revised = {key: SETTING_REVISIONS[key] for key in sorted(SETTING_REVISIONS) if key in settings}
    if revised:
        extra["setting_revisions"] = revised
    return {"revision": revision, "job": asdict(job), "settings": settings, **extra}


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
    shared = settings.get("shared_start_blocks", 0)
    if shared and "shared_start_blocks" in dict(overrides):
        # The same budget: the shared start's blocks come out of every vector's global blocks.
        taken = round(shared / settings["n_reference_vectors"])
        if taken >= settings["n_global_blocks"]:
            raise ValueError(
                f"shared_start_blocks={shared} would take {taken} of each reference vector's "
                f"{settings['n_global_blocks']} global blocks in preset {preset!r}: at most "
                f"{(settings['n_global_blocks'] - 1) * settings['n_reference_vectors']} leave each vector one"
            )
        settings["n_global_blocks"] -= taken
    return settings


def offline_updates(settings: dict[str, Any]) -> int:
    """HiP3's offline gradient updates, (S + n (Tg + 2 Tl)) Te with S the shared start's blocks: every offline budget."""
    per_vector = settings["n_global_blocks"] + 2 * settings["n_local_blocks"]
    blocks = settings.get("shared_start_blocks", 0) + settings["n_reference_vectors"] * per_vector
    return blocks * settings["block_steps"]


def budget(settings: dict[str, Any]) -> dict[str, int]:
    """The real budgets of a preset: offline gradient updates, online env steps, updates per env step."""
    return {
        "offline_updates": offline_updates(settings),
        "online_steps": settings["n_timesteps"],
        "updates_per_step": settings["gradient_steps"],
    }
