"""The executors: Ray tasks that are retried and checked for a shared folder, and the same results as local processes."""

import functools
import glob
import os
import sys

import numpy as np
import pandas as pd
import pytest
from conftest import TINY_HIP3, as_offline_dataset, hopper_random_transitions

import sb3_hip3.common.parallel as parallel
from sb3_hip3.benchmark import execute, main, run_benchmark
from sb3_hip3.benchmark import schedule as benchmark_schedule
from sb3_hip3.common.parallel import RayExecutor, check_workers_see, connect_ray
from sb3_hip3.hip3 import HiP3
from sb3_hip3.train import parse_args

CELL = [("Hopper-v4", "random")]


@pytest.fixture(scope="module")
def ray():
    """The ray module, its functions of this test file sent to the workers by value (the workers cannot import it)."""
    ray = pytest.importorskip("ray")
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    with pytest.MonkeyPatch.context() as patch:
        # No usage report to Ray's servers from a test run (CI reaches no network beyond the package registries).
        patch.setenv("RAY_USAGE_STATS_ENABLED", "0")
        yield ray
        ray.shutdown()


@pytest.fixture
def local_ray(ray):
    """A local Ray of 2 CPUs on this machine (started once for the file, again after a test that shut it down)."""
    connect_ray("local", num_cpus=2)
    return ray


def _count_attempt(folder, name):
    """One more attempt of ``name``, recorded as one byte in ``folder``; the attempts so far."""
    path = os.path.join(folder, name)
    with open(path, "a") as file:
        file.write("x")
    return os.path.getsize(path)


def _dies_the_first_time(folder, value):
    if _count_attempt(folder, "call") == 1:
        os._exit(1)  # the worker process dies, as on a killed or lost node
    return value * 2


def _always_raises(folder):
    _count_attempt(folder, "call")
    raise ValueError("bad input for this job")


def _execute_or_die(folder, victim, job, layout, preset, device, pool_jobs):
    """The benchmark's job runner, except that ``victim``'s worker dies at its first attempt."""
    if _count_attempt(folder, job.name) == 1 and job.name == victim:
        os._exit(1)
    return execute(job, layout, preset, device, pool_jobs)


def test_a_task_whose_worker_died_runs_again(local_ray, tmp_path):
    future = RayExecutor(max_retries=1).submit(_dies_the_first_time, str(tmp_path), 21)
    assert future.result(timeout=120) == 42
    assert os.path.getsize(tmp_path / "call") == 2


def test_a_task_that_keeps_failing_is_retried_once_then_reported(local_ray, tmp_path):
    future = RayExecutor(max_retries=1).submit(_always_raises, str(tmp_path))
    with pytest.raises(ValueError, match="bad input for this job"):
        future.result(timeout=120)
    assert os.path.getsize(tmp_path / "call") == 2


def test_capacity_is_what_the_cluster_runs_at_once(local_ray):
    assert len(local_ray.nodes()) == 1  # this machine alone
    assert RayExecutor(num_cpus=1).capacity == 2
    assert RayExecutor(num_cpus=2).capacity == 1
    with pytest.raises(ValueError, match="num_cpus > 0"):
        RayExecutor(num_cpus=0)


def test_workers_that_do_not_see_the_folder_are_refused(ray, tmp_path, monkeypatch):
    driver, worker = tmp_path / "driver", tmp_path / "worker"
    (driver / "results").mkdir(parents=True)
    (driver / "data.npz").write_bytes(b"")
    worker.mkdir()
    (worker / "README").write_text("the workers' folder")
    monkeypatch.chdir(driver)
    ray.shutdown()
    # The workers run in a copy of another folder: /proc/self/cwd names a different folder there than here, as a
    # path on a disk that only the driver's node has would.
    ray.init(
        address="local",
        num_cpus=1,
        include_dashboard=False,
        log_to_driver=False,
        runtime_env={"working_dir": str(worker)},
    )
    try:
        here = "/proc/self/cwd"
        check_workers_see(str(tmp_path), [str(driver / "data.npz")])  # absolute paths: seen
        with pytest.raises(RuntimeError, match=r"does not see /proc/self/cwd/results/\.sb3_hip3-shared-.*data\.npz.*NFS"):
            check_workers_see(f"{here}/results", [f"{here}/data.npz"])
        assert os.listdir(driver / "results") == []  # the token file is gone
    finally:
        ray.shutdown()


def test_train_refuses_the_ray_executor_without_ray(monkeypatch, capsys):
    def missing():
        raise ImportError('Ray is an optional dependency of sb3_hip3: pip install -e ".[ray]"')

    monkeypatch.setattr(parallel, "_import_ray", missing)
    with pytest.raises(SystemExit) as exit_info:
        parse_args(["--env", "Hopper-v4", "--executor", "ray"])
    assert exit_info.value.code == 2 and 'pip install -e ".[ray]"' in capsys.readouterr().err
    with pytest.raises(ImportError, match="optional dependency"):
        HiP3("Hopper-v4", executor="ray")
    with pytest.raises(ValueError, match="executor must be one of"):
        HiP3("Hopper-v4", executor="dask")


def test_a_hip3_saved_with_the_ray_executor_loads_without_ray(ray, tmp_path, monkeypatch):
    path = tmp_path / "hip3.zip"
    HiP3("Hopper-v4", executor="ray", **{**TINY_HIP3, "n_jobs": 2}).save(path)

    def missing():
        raise ImportError("no ray here")

    monkeypatch.setattr(parallel, "_import_ray", missing)
    loaded = HiP3.load(path, device="cpu")
    assert loaded.executor == "process" and loaded.n_jobs == 2


@pytest.mark.slow
@pytest.mark.parametrize("pool_trainer", ["process", "batched"])
def test_hip3_builds_the_same_pool_on_ray_as_in_processes(local_ray, tmp_path, pool_trainer):
    """Each task (a vector's job, or a lockstep group of jobs) computes on a Ray worker what it computes in a process."""
    dataset = as_offline_dataset(hopper_random_transitions(2000, seed=0))
    settings = {**TINY_HIP3, "n_jobs": 2, "pool_trainer": pool_trainer}
    if pool_trainer == "batched":
        # Groups (0, 2) and (1,): one group of two vectors in lockstep.
        settings.update(n_reference_vectors=3, n_offline_policies=9)
    pools = {}
    for executor in ("process", "ray"):
        hip3 = HiP3("Hopper-v4", run_dir=str(tmp_path / executor), executor=executor, **settings)
        pools[executor] = hip3.learn_offline(dataset).pool
    assert pools["ray"].names == pools["process"].names
    np.testing.assert_array_equal(pools["ray"].objectives, pools["process"].objectives)
    observations = dataset.observations[:8]
    for on_ray, in_process in zip(pools["ray"], pools["process"]):
        expected = in_process.load_model("cpu").predict(observations, deterministic=True)[0]
        np.testing.assert_array_equal(on_ray.load_model("cpu").predict(observations, deterministic=True)[0], expected)


@pytest.mark.slow
def test_smoke_benchmark_on_ray_writes_the_process_pools_scores(ray, tmp_path):
    methods = ["sac", "mopo_mbpo"]
    argv = ["--preset", "smoke", "--only", "hopper-random", "--seeds", "0", "--methods", *methods, "--jobs", "2"]
    ray.shutdown()  # the benchmark starts its own local Ray and shuts it down after
    assert main([*argv, "--out", str(tmp_path / "process")]) == 0
    assert main([*argv, "--out", str(tmp_path / "ray"), "--ray", "local"]) == 0
    assert not ray.is_initialized()
    runs = {
        name: pd.read_csv(tmp_path / name / "smoke" / "runs.csv").sort_values(["method", "task", "online_steps"])
        for name in ("process", "ray")
    }
    assert set(runs["ray"]["method"]) == set(methods) and len(runs["ray"]) == len(runs["process"])
    columns = ["method", "task", "seed", "online_steps", "normalized_score", "return"]
    pd.testing.assert_frame_equal(runs["ray"][columns].reset_index(drop=True), runs["process"][columns].reset_index(drop=True))


@pytest.mark.slow
def test_a_benchmark_job_whose_worker_died_runs_again_and_no_finished_one_does(local_ray, tmp_path, monkeypatch):
    attempts, out = tmp_path / "attempts", str(tmp_path / "results")
    attempts.mkdir()
    victim = "online-sac-hopper-random-novel-seed0"
    monkeypatch.setattr(benchmark_schedule, "execute", functools.partial(_execute_or_die, str(attempts), victim))
    kwargs = {"cells": CELL, "seeds": (0,), "methods": ("sac",), "progress_bar": False, "ray_address": "local"}
    runs = benchmark_schedule.run_benchmark("smoke", out, **kwargs)
    assert set(runs["task"]) == {"same", "novel"}
    counts = {name: os.path.getsize(attempts / name) for name in os.listdir(attempts)}
    assert counts == {victim: 2, "online-sac-hopper-random-same-seed0": 1}
    # A second run finds both done: no job runs again, on Ray as in processes.
    benchmark_schedule.run_benchmark("smoke", out, **kwargs)
    assert {name: os.path.getsize(attempts / name) for name in os.listdir(attempts)} == counts
    assert len(glob.glob(os.path.join(out, "smoke", "jobs", "*", "done.json"))) == 2


@pytest.mark.slow
def test_a_pool_built_in_two_processes_is_the_pool_built_in_one(tmp_path):
    pools = {}
    for pool_jobs in (1, 2):
        out = tmp_path / f"pool-jobs-{pool_jobs}"
        run_benchmark(
            "smoke", str(out), cells=[("Hopper-v4", "random")], tasks=("same",), seeds=(0,), methods=("hip3",),
            jobs=1, progress_bar=False, pool_jobs=pool_jobs,
        )  # fmt: skip
        pools[pool_jobs] = pd.read_csv(out / "smoke" / "pools.csv")
    assert len(pools[1]) == 4
    # Every vector's policies, their model-rollout objectives and real returns, to the bit.
    pd.testing.assert_frame_equal(pools[2], pools[1])
    with pytest.raises(ValueError, match="pool_jobs counts processes"):
        run_benchmark("smoke", str(tmp_path / "bad"), pool_jobs=0)
