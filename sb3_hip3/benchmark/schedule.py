"""
The plan (the jobs of a benchmark or an ablation in dependency stages, and each job's prerequisites) and
:func:`run_benchmark`, which runs the jobs not yet done on a local process pool or a Ray cluster, each as soon as its
prerequisites are done, and writes the report.
"""

import contextlib
import os
import tempfile
from collections.abc import Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Executor, Future, wait
from dataclasses import replace
from typing import Any

import pandas as pd
from tqdm.auto import tqdm

from sb3_hip3.benchmark.protocol import (
    ABLATION_METHODS,
    ABLATIONS,
    DATASET_FREE_METHODS,
    DEFAULT_METHODS,
    METHODS,
    PEER_METHODS,
    TASKS,
    TRACKED_CELLS,
    Job,
)
from sb3_hip3.benchmark.report import collect_pools, collect_runs, collect_switch, write_report
from sb3_hip3.benchmark.runners import execute
from sb3_hip3.benchmark.settings import preset_settings
from sb3_hip3.benchmark.store import Layout, finished_twin, has_current_result, is_done, results_folder
from sb3_hip3.common.parallel import process_executor, ray_executor
from sb3_hip3.peers import ensure_d3rlpy_venv
from sb3_hip3.recipes import make_pool_builder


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

    :param methods: the methods to run; with an ``ablation``, those of them it applies to
        (:data:`~sb3_hip3.benchmark.protocol.ABLATION_METHODS`, HiP3 alone for most), each in every variant.
    :param variant_names: the ablation's variants to run (default: all of them).
    """
    variants: list[tuple[str, str, dict[str, Any]]] = [(method, "", {}) for method in methods]
    if ablation is not None:
        chosen = ablation_variants(ablation, variant_names)
        ablated = [method for method in methods if method in ABLATION_METHODS.get(ablation, ("hip3",))] or ["hip3"]
        variants = [(method, name, overrides) for method in ablated for name, overrides in chosen.items()]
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


def prerequisites(stages: Sequence[Sequence[Job]]) -> dict[Job, set[Job]]:
    """
    The jobs of earlier stages each job of ``stages`` waits for (:func:`_serves`): no job waits for a whole stage, so
    the offline stage of seed 0 runs while the ensemble of seed 2 is still fitting.
    """
    needs: dict[Job, set[Job]] = {}
    earlier: list[Job] = []
    for stage in stages:
        for job in stage:
            needs[job] = {other for other in earlier if _serves(other, job)}
        earlier.extend(stage)
    return needs


def jobs_to_run(stages: Sequence[Sequence[Job]], needs: dict[Job, set[Job]], layout: Layout) -> list[Job]:
    """
    The jobs of ``stages`` to run, in plan order (a free worker takes the earliest stage's job whose prerequisites are
    done): those without a current result, and those whose result is current but whose artifact is gone (a fresh
    clone: results are committed without their artifacts) only where a job that runs reads it. An online job that
    copies a finished twin (:func:`~sb3_hip3.benchmark.store.finished_twin`) reads nothing: its prerequisites are
    dropped from ``needs``, so a fresh clone copies it without rebuilding its ensemble and pool.
    """
    pending = [job for stage in stages for job in stage if not is_done(job, layout)]
    for job in pending:
        if job.kind == "online" and finished_twin(job, layout) is not None:
            needs[job] = set()
    needed = {job for job in pending if not has_current_result(job, layout)}
    rebuildable = set(pending) - needed
    frontier = list(needed)
    while frontier:
        for earlier in needs[frontier.pop()]:
            if earlier in rebuildable and earlier not in needed:
                needed.add(earlier)
                frontier.append(earlier)
    return [job for job in pending if job in needed]


def _serves(earlier: Job, job: Job) -> bool:
    """
    Whether ``job`` reads what ``earlier`` made: a copy its twin (the same job on another dataset); any other job its
    dataset; an offline job, and the online job of a model-based method, the ensemble of its seed; an online job the
    offline stage of its method and seed.
    """
    if job.method in DATASET_FREE_METHODS:
        return earlier.kind == "online" and replace(earlier, dataset=job.dataset) == job
    if (earlier.env_id, earlier.dataset) != (job.env_id, job.dataset):
        return False
    if earlier.kind == "dataset":
        return True
    if earlier.seed != job.seed:
        return False
    if earlier.kind == "ensemble":
        return job.method not in PEER_METHODS
    return earlier.kind == "offline" and job.kind == "online" and earlier.method == job.method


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
                    make_pool_builder("hip3", env_id, settings, run_dir=run_dir)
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
    device: str = "cpu",
    ray_address: str | None = None,
    gpus_per_job: float = 0.25,
    pool_jobs: int = 1,
) -> pd.DataFrame:
    """
    Run (or resume) the benchmark and write ``runs.csv``, ``REPORT.md`` and the curves under ``<out_dir>/<preset>``.

    :param jobs: parallel jobs: the local processes, or the CPUs of the local Ray instance ``ray_address="local"``
        starts.
    :param command: the command line to quote in the report.
    :param variants: with ``ablation``, the variants to run (default: all); the report covers every finished one.
    :param device: PyTorch device of every job's networks (``"cpu"``: the protocol's one thread per job).
    :param ray_address: None runs the jobs in local processes; otherwise each job is a Ray task of one CPU, retried
        once if it fails, on a local Ray (``"local"``) or the cluster at this address (``"auto"``, ``"<head>:6379"``),
        whose every node must see ``out_dir`` and ``data_dir`` at the same paths.
    :param gpus_per_job: with Ray and a CUDA ``device``, the share of a GPU each job asks for.
    :param pool_jobs: processes for the reference vectors of each HiP3 (or LS-pool) offline job, besides ``jobs``:
        the same pool, sooner where cores are free (``jobs=1, pool_jobs=2`` gives one cell's pool both of 2 cores;
        ``benchmarks/results/pool.md``: 5 vectors at 128 units in 111 s on one core, 86 s on two).
    :return: the runs table (one row per evaluation of every finished online job).
    :raises RuntimeError: after the report is written, when a job failed: naming each failure and its log, and the
        jobs not run because they read what a failed job makes (every other job ran).
    """
    if pool_jobs < 1:
        raise ValueError(f"pool_jobs counts processes, at least 1: got {pool_jobs}")
    unknown = set(methods) - set(METHODS)
    if unknown:
        raise ValueError(f"Unknown methods {sorted(unknown)}: expected some of {', '.join(METHODS)}")
    if ablation is not None and ablation not in ABLATIONS:
        raise ValueError(f"Unknown ablation {ablation!r}: expected one of {', '.join(ABLATIONS)}")
    if variants is not None and ablation is None:
        raise ValueError("variants selects among an ablation's variants: give the ablation too")
    if ablation is not None:
        check_ablation(ablation, cells, preset, variants)
    if ray_address is not None:
        # Ray workers do not share this process's working folder.
        out_dir, data_dir = os.path.abspath(out_dir), None if data_dir is None else os.path.abspath(data_dir)
    layout = Layout(results_folder(out_dir, preset, ablation), data_dir, preset, results_root=out_dir)
    # What a job reads from outside the results folder: the ready datasets (those the benchmark makes land inside it)
    # and the d3rlpy peers' venv.
    inputs = {path for path in (layout.dataset_path(*cell) for cell in cells) if os.path.exists(path)}
    if any(method in PEER_METHODS for method in methods):
        # Built once here (minutes, a download), not inside the first peer job.
        inputs.add(ensure_d3rlpy_venv())
    stages = plan(preset, cells, tasks, seeds, methods, ablation, layout, variants)
    needs = prerequisites(stages)
    waiting = jobs_to_run(stages, needs, layout)
    finished = set(needs) - set(waiting)
    bar = tqdm(total=len(needs), desc="benchmark jobs", unit="job", disable=not progress_bar)
    bar.update(len(finished))
    failures: list[str] = []
    with _job_executor(jobs, ray_address, device, gpus_per_job, out_dir, sorted(inputs)) as (executor, slots):
        running: dict[Future, Job] = {}
        while True:
            # A failed job's dependents never become ready (what they read is missing); every other job still runs,
            # so that one failure in a night's run does not stop the cells it does not touch.
            ready = [job for job in waiting if needs[job] <= finished]
            for job in ready[: slots - len(running)]:
                waiting.remove(job)
                running[executor.submit(execute, job, layout, preset, device, pool_jobs)] = job
            if not running:
                break
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in done:
                job = running.pop(future)
                bar.update(1)
                if future.exception() is None:
                    finished.add(job)
                else:
                    failures.append(f"{job.name}: {future.exception()!r} (see {layout.job_dir(job)}/log.txt)")
    bar.close()
    runs = collect_runs(layout)
    write_report(layout, runs, preset, ablation, command, pools=collect_pools(layout), switch=collect_switch(layout))
    if failures:
        skipped = f"\nNot run, as they read what a failed job makes: {', '.join(sorted(job.name for job in waiting))}"
        raise RuntimeError("Benchmark jobs failed:\n" + "\n".join(failures) + (skipped if waiting else ""))
    return runs


@contextlib.contextmanager
def _job_executor(
    jobs: int, ray_address: str | None, device: str, gpus_per_job: float, results_root: str, inputs: Sequence[str]
) -> Iterator[tuple[Executor, int]]:
    """
    The executor of the benchmark's jobs and how many of them run at once: ``jobs`` local processes, or Ray tasks
    (as many as the cluster has CPUs, a failed one retried once) after every node is seen to reach ``results_root``
    (this benchmark's folder and the sibling ones whose finished twins a job copies) and ``inputs``. A Ray instance
    this started is shut down after.
    """
    if ray_address is None:
        with process_executor(jobs) as executor:
            yield executor, jobs
        return
    num_gpus = gpus_per_job if device.startswith("cuda") else 0.0
    with ray_executor(ray_address, jobs, results_root, inputs, num_gpus) as executor:
        yield executor, executor.capacity
