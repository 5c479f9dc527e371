"""
What each job does: make a dataset, fit an ensemble, run a method's offline stage or its online run, and
:func:`execute`, which runs one job in a worker process and records its result.
"""

import contextlib
import json
import os
import platform
import shutil
import time
import traceback
from dataclasses import asdict
from typing import Any, TextIO

import gymnasium as gym
import mujoco
import numpy as np
import torch as th
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.utils import get_device

from sb3_hip3.baselines import MOPO, MOPO_CONFIGS
from sb3_hip3.baselines.mbpo import MBPO_ROLLOUT_SCHEDULES
from sb3_hip3.baselines.mopo import MOPO_UNCERTAINTY
from sb3_hip3.benchmark.protocol import PEER_METHODS, Job
from sb3_hip3.benchmark.settings import method_settings, offline_updates, preset_settings, settings_hash
from sb3_hip3.benchmark.store import Layout, finished_ensemble_twin, finished_twin, pool_digest, write_json
from sb3_hip3.common.evaluation import SWITCH_STEPS, evaluation_seed
from sb3_hip3.common.families import env_family
from sb3_hip3.common.io import atomic_path, hold_exclusively, save_atomically
from sb3_hip3.data import OfflineDataset, load_dataset, make_dataset
from sb3_hip3.dynamics import ProbabilisticEnsemble
from sb3_hip3.envs import novel_env_id
from sb3_hip3.hip3 import HiP3
from sb3_hip3.hip3.diagnostics import pool_table
from sb3_hip3.hyperparameters import load_hyperparams
from sb3_hip3.peers import run_d3rlpy
from sb3_hip3.recipes import fit_ensemble, learn_online, make_online_learner, make_pool_builder, train_mopo

#: Real same-task episodes per pool policy in ``pools.csv``.
POOL_EPISODES = 5


def _sac_kwargs(settings: dict[str, Any]) -> dict[str, Any]:
    """The SAC settings of HiP3's preset every SAC-based method is given."""
    return {key: settings[key] for key in ("learning_rate", "batch_size", "gamma", "tau", "policy_kwargs")}


def build_hip3(job: Job, layout: Layout, preset: str, device: str = "cpu", n_jobs: int = 1) -> HiP3:
    """
    The HiP3 (or LS pool) of ``job``'s method with the preset's settings, its run folder ``job``'s offline artifacts.

    :param n_jobs: processes for its reference vectors (HiP3's ``n_jobs``: the same pool, built faster).
    """
    settings = preset_settings(job.env_id, preset, job.overrides)  # all of it: HiP3 and the LS pool read every key
    settings.pop("n_timesteps")
    run_dir = layout.offline_dir(job)
    os.makedirs(os.path.join(run_dir, "model"), exist_ok=True)
    shared_model = os.path.join(run_dir, "model", "ensemble.pt")
    if not os.path.exists(shared_model):
        # Atomically: an interrupted copy must not leave a truncated model that every later run would load.
        with atomic_path(shared_model) as tmp:
            shutil.copyfile(layout.ensemble_path(job.env_id, job.dataset, job.seed), tmp)
    if job.method == "ls_pool":
        # As many penalties as HiP3 has reference vectors in this preset: the same offline budget.
        penalties = load_hyperparams("ls_pool", job.env_id, preset=preset)["penalties"]
        settings["penalties"] = penalties[: settings.pop("n_reference_vectors")]
    common: dict[str, Any] = {"run_dir": run_dir, "n_jobs": n_jobs, "seed": job.seed, "device": device, "verbose": 0}
    return make_pool_builder(job.method, job.env_id, settings, **common)


def run_dataset_job(job: Job, layout: Layout, preset: str, device: str) -> None:
    sizes = {"smoke": 2_000, "mini": 100_000, "paper": 1_000_000}
    size = None if job.dataset == "medium-replay" else sizes[preset]
    cache = os.path.join(layout.root, "datasets", "cache")
    make_dataset(job.env_id, job.dataset, size, seed=0, cache_dir=cache).save(layout.dataset_path(job.env_id, job.dataset))


def run_ensemble_job(job: Job, layout: Layout, preset: str, device: str) -> list[dict[str, Any]]:
    """
    Fit the world model of ``job``'s dataset and seed, or copy the one another results folder fitted with the same
    settings to the same data (:func:`~sb3_hip3.benchmark.store.finished_ensemble_twin`: a Hopper fit is 10-80 minutes).

    :return: one record: the data's ``dataset_sha256``, the elites' mean ``holdout_mse`` and ``fitted_in``, the
        results folder whose job fitted the model (a copy's record is the original's).
    """
    settings = preset_settings(job.env_id, preset)
    dataset = load_dataset(layout.dataset_path(job.env_id, job.dataset), env_id=job.env_id)
    digest = dataset.content_hash()
    path = layout.ensemble_path(job.env_id, job.dataset, job.seed)
    twin = finished_ensemble_twin(job, layout, digest)
    if twin is not None:
        fitted, records = twin
        print(f"== the same settings and data as {fitted}: that model is copied")
        with atomic_path(path) as tmp:
            shutil.copyfile(fitted, tmp)
        # Read back: a truncated or foreign file fails here, by name, not in the jobs that load it.
        ProbabilisticEnsemble.load(path, device=device)
        return records
    ensemble = fit_ensemble(
        job.env_id, dataset, settings["ensemble_kwargs"], settings["model_fit_kwargs"], seed=job.seed, device=device
    )
    ensemble.save(path)
    holdout_mse = float(np.mean(np.asarray(ensemble.holdout_mse)[ensemble.elites.cpu().numpy()]))
    return [{"dataset_sha256": digest, "holdout_mse": holdout_mse, "fitted_in": os.path.basename(layout.root)}]


def mopo_training_kwargs(
    job: Job, layout: Layout, preset: str, dataset: OfflineDataset, device: str = "cpu"
) -> dict[str, Any]:
    """
    :func:`~sb3_hip3.recipes.train_mopo`'s arguments for ``job``'s MOPO offline stage: MOPO's (h, lambda) for the
    dataset, the shared ensemble read with MOPO's uncertainty, and HiP3's offline budget.
    """
    settings = method_settings(job, preset)
    key = (env_family(job.env_id), job.dataset)
    if key not in MOPO_CONFIGS:
        raise ValueError(f"MOPO has no (horizon, penalty) for {key}: known are {sorted(MOPO_CONFIGS)}")
    horizon, penalty = MOPO_CONFIGS[key]
    ensemble = ProbabilisticEnsemble.load(layout.ensemble_path(job.env_id, job.dataset, job.seed), device=device)
    # The shared model, read with the uncertainty MOPO's lambdas were tuned for (the fit does not depend on it).
    ensemble.uncertainty = MOPO_UNCERTAINTY
    return {
        "ensemble": ensemble,
        "dataset": dataset,
        "env_id": job.env_id,
        "rollout_length": horizon,
        "rollout_batch_size": settings["offline_rollout_batch_size"],
        "penalty_coef": penalty,
        "updates": offline_updates(settings),
        # HiP3's offline budget, so HiP3's offline Polyak coefficient (the same ratio to Table 6's budget).
        "sac_kwargs": {**_sac_kwargs(settings), "tau": settings["offline_tau"]},
        "log_dir": os.path.join(layout.offline_dir(job), "logs"),
        "seed": job.seed,
        "device": device,
        # One log row per 1,000 updates rather than SB3's one per 4 (very short) model episodes.
        "log_interval": max(1, 4_000 // horizon),
    }


def run_offline_job(job: Job, layout: Layout, preset: str, device: str, pool_jobs: int = 1) -> list[dict[str, Any]] | None:
    """
    The offline stage; a pool's job returns its :func:`~sb3_hip3.hip3.diagnostics.pool_table` (``pools.csv``).

    :param pool_jobs: processes for a pool's reference vectors.
    """
    dataset = load_dataset(layout.dataset_path(job.env_id, job.dataset), env_id=job.env_id)
    if job.method in ("hip3", "ls_pool"):
        hip3 = build_hip3(job, layout, preset, device, n_jobs=pool_jobs).learn_offline(dataset)
        assert hip3.pool is not None
        seed = evaluation_seed(job.seed)
        return pool_table(hip3.pool, job.env_id, n_episodes=POOL_EPISODES, seed=seed, algorithm=hip3.pool_algorithm)
    mopo = train_mopo(**mopo_training_kwargs(job, layout, preset, dataset, device))
    save_atomically(mopo, os.path.join(layout.offline_dir(job), "mopo.zip"))
    return None


def online_learner_kwargs(job: Job, preset: str) -> dict[str, Any]:
    """
    The constructor arguments of a SAC, MBPO or MOPO + MBPO online job's learner
    (:func:`~sb3_hip3.recipes.make_online_learner`) under ``preset``.
    """
    settings = method_settings(job, preset)
    hyperparams = {**_sac_kwargs(settings), "gradient_steps": settings["gradient_steps"]}
    if job.method == "sac":
        hyperparams["learning_starts"] = load_hyperparams("sac", job.env_id, preset=preset).get("learning_starts", 100)
        return hyperparams
    hyperparams.update(
        ensemble_kwargs=settings["ensemble_kwargs"],
        model_train_freq=settings["model_train_freq"],
        rollout_schedule=MBPO_ROLLOUT_SCHEDULES[env_family(job.env_id)],
        rollout_batch_size=settings["online_rollout_batch_size"],
        model_retain_epochs=settings["model_retain_epochs"],
        real_ratio=settings["real_ratio"],
        model_fit_kwargs=settings["model_fit_kwargs"],
    )
    # MOPO + MBPO starts from a trained policy: it learns from its first real step.
    sac_start = load_hyperparams("sac", job.env_id, preset=preset).get("learning_starts", 100)
    hyperparams["learning_starts"] = 0 if job.method == "mopo_mbpo" else sac_start
    return hyperparams


def run_online_job(job: Job, layout: Layout, preset: str, device: str) -> list[dict[str, Any]]:
    settings = method_settings(job, preset)
    task_env = job.env_id if job.task == "same" else novel_env_id(job.env_id)
    log_dir = os.path.join(layout.job_dir(job), "logs")
    if job.method in ("hip3", "ls_pool"):
        hip3 = build_hip3(job, layout, preset, device)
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
    offline = None
    if job.method == "mopo_mbpo":
        offline_job = Job("offline", "mopo_mbpo", job.env_id, job.dataset, job.seed)
        mopo = MOPO.load(os.path.join(layout.offline_dir(offline_job), "mopo.zip"), device=device)
        ensemble = ProbabilisticEnsemble.load(layout.ensemble_path(job.env_id, job.dataset, job.seed), device=device)
        offline = (mopo, ensemble)
    hyperparams = online_learner_kwargs(job, preset)
    model = make_online_learner(job.method, env, job.env_id, hyperparams, offline=offline, seed=job.seed, device=device)
    return learn_online(
        model,
        task_env,
        job.env_id,
        settings["n_timesteps"],
        settings["eval_freq"],
        settings["n_eval_episodes"],
        log_dir,
        seed=job.seed,
        switch_steps=SWITCH_STEPS if job.method == "mopo_mbpo" else (),
    )


def machine_record(device: str = "cpu") -> dict[str, str]:
    """
    What a result's bits may depend on besides the code and its settings: the processor (its vector instructions
    choose torch's CPU kernels), the accelerator, and the numerical libraries. A job repeats to the bit on one
    machine; rebuilt on another it need not (HalfCheetah random's pools,
    ``benchmarks/results/mini-ablation-critic_start/FINDINGS.md``). A copied ensemble's record names the results
    folder of its fit (``fitted_in``), whose ``done.json`` holds the fit's machine.
    """
    cpu = platform.processor() or platform.machine()
    if os.path.exists("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as file:
            cpu = next((line.split(":", 1)[1].strip() for line in file if line.startswith("model name")), cpu)
    resolved = get_device(device)
    return {
        "cpu": cpu,
        "cpu_capability": th.backends.cpu.get_cpu_capability(),
        "device": th.cuda.get_device_name(resolved) if resolved.type == "cuda" else resolved.type,
        "torch": th.__version__,
        "numpy": np.__version__,
        "mujoco": mujoco.__version__,
        "python": platform.python_version(),
    }


def execute(job: Job, layout: Layout, preset: str, device: str = "cpu", pool_jobs: int = 1) -> str:
    """
    Run one job in this process (one torch thread), its output in ``<job_dir>/log.txt``; returns its name.

    The process holds the job's log for the whole job (:func:`~sb3_hip3.common.io.hold_exclusively`): a second process
    given the same job, such as a restarted runner beside a worker its stopped predecessor left running, fails at once
    and writes nothing of the job's. Its ``done.json`` records the machine that computed it (:func:`machine_record`); a
    job that copies a finished twin keeps the twin's time and machine.

    :param pool_jobs: processes (of one torch thread each) for the reference vectors of a HiP3 or LS-pool offline job.
    :raises RuntimeError: another process is running the job.
    """
    th.set_num_threads(1)
    job_dir = layout.job_dir(job)
    os.makedirs(job_dir, exist_ok=True)
    with open(os.path.join(job_dir, "log.txt"), "a") as log:
        hold_exclusively(log, f"job {job.name}")
        return _execute_held(job, layout, preset, device, pool_jobs, log)


def _execute_held(job: Job, layout: Layout, preset: str, device: str, pool_jobs: int, log: TextIO) -> str:
    """:func:`execute` once this process holds the job's ``log``."""
    job_dir = layout.job_dir(job)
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
        log.write(f"== {job.name}: the same settings as {source}, whose result is copied\n")
        # No compute was spent here: the run's time stays with the job that ran it.
        result.update(job=asdict(job), settings_hash=expected_hash, same_as=source, wall_s=0.0)
        write_json(os.path.join(job_dir, "done.json"), result)
        return job.name
    # The pool it reads, as its offline result names it before the run (a copy above keeps its twin's).
    pool = pool_digest(job, layout)
    start = time.perf_counter()
    with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        print(f"== {job.name} started {time.strftime('%Y-%m-%d %H:%M:%S')} (pid {os.getpid()})")
        try:
            if job.kind == "offline":
                records = run_offline_job(job, layout, preset, device, pool_jobs)
            else:
                runner = {"dataset": run_dataset_job, "ensemble": run_ensemble_job}.get(job.kind, run_online_job)
                records = runner(job, layout, preset, device)
        except Exception:
            traceback.print_exc()
            raise
    result = {
        "job": asdict(job),
        "settings_hash": expected_hash,
        "wall_s": time.perf_counter() - start,
        "machine": machine_record(device),
        **({} if pool is None else {"pool_digest": pool}),
        "records": records or [],
    }
    write_json(os.path.join(job_dir, "done.json"), result)
    return job.name
