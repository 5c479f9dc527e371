"""
What running the benchmark's jobs on Ray costs against the local process pool: the wall time of one smoke job list
with 1 and 2 workers each way, interleaved in one run on this machine, and Ray's overhead per job.

Three ways: local processes; ``--ray local`` (the run starts and stops its own Ray instance); and, with ``--cluster``,
``--ray auto`` joining a Ray cluster of this one node started before the run (``ray start --head --num-cpus N``, as a
cluster's users do once for many runs; stopped after it, outside the timing). Every configuration runs the same jobs
into a fresh results folder from one ready dataset (so no run waits on a dataset job). The overhead per job is (Ray's
wall time less its local start-up, less the process pool's at the same worker count) over the number of jobs; the
start-up (``ray.init`` of a local instance and its shutdown) is timed apart.

    python benchmarks/bench_ray.py --seeds 0 1 --methods sac mopo_mbpo --repeats 2 --out benchmarks/results/ray.md
    python benchmarks/bench_ray.py --seeds 0 1 2 3 --methods sac mbpo --repeats 2 --out benchmarks/results/ray.md \
        --append
"""

import argparse
import glob
import os
import shlex
import subprocess
import sys
import tempfile
import time

import numpy as np
from bench_critic_ascent import write_table

from sb3_hip3.benchmark import run_benchmark
from sb3_hip3.common.parallel import connect_ray
from sb3_hip3.data import make_dataset

CELL = ("Hopper-v4", "random")


def timed_run(out: str, data_dir: str, workers: int, executor: str, seeds: list[int], methods: list[str]) -> tuple[float, int]:
    """
    Wall seconds of the smoke job list in ``out`` on ``workers`` processes or Ray CPUs, and the jobs it ran.

    :param executor: ``"process"``, ``"ray"`` (a local instance of the run's own) or ``"ray cluster"`` (a running
        cluster of ``workers`` CPUs, started here before the timing and stopped after it).
    """
    if executor == "ray cluster":
        ray_cli = ["ray", "start", "--head", f"--num-cpus={workers}", "--include-dashboard=false"]
        subprocess.run([*ray_cli, "--disable-usage-stats"], check=True, capture_output=True)
    address = {"process": None, "ray": "local", "ray cluster": "auto"}[executor]
    try:
        start = time.perf_counter()
        run_benchmark(
            "smoke",
            out,
            data_dir,
            cells=[CELL],
            seeds=seeds,
            methods=methods,
            jobs=workers,
            progress_bar=False,
            ray_address=address,
        )
        wall = time.perf_counter() - start
    finally:
        if executor == "ray cluster":
            subprocess.run(["ray", "stop"], check=True, capture_output=True)
    return wall, len(glob.glob(os.path.join(out, "smoke", "jobs", "*", "done.json")))


def ray_start_up() -> float:
    """Seconds to start a local Ray instance of 2 CPUs and shut it down."""
    import ray

    start = time.perf_counter()
    connect_ray("local", num_cpus=2)
    ray.shutdown()
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--methods", nargs="+", default=["sac", "mopo_mbpo"])
    parser.add_argument("--repeats", type=int, default=2, help="rounds of the configurations, interleaved")
    parser.add_argument("--out", default=None)
    parser.add_argument("--append", action="store_true", help="add this run's table to --out instead of replacing it")
    parser.add_argument("--cluster", action="store_true", help="also join a running one-node Ray cluster (--ray auto)")
    args = parser.parse_args(argv)
    executors = ["process", "ray", *(["ray cluster"] if args.cluster else [])]
    configurations = [(executor, workers) for workers in (1, 2) for executor in executors]
    walls: dict[tuple[str, int], list[float]] = {configuration: [] for configuration in configurations}
    n_jobs = 0
    with tempfile.TemporaryDirectory(prefix="bench-ray-") as scratch:
        data_dir = os.path.join(scratch, "data")
        make_dataset(CELL[0], CELL[1], 2_000, seed=0).save(os.path.join(data_dir, "hopper-random.npz"))
        start_ups = [ray_start_up() for _ in range(args.repeats)]
        for round_index in range(args.repeats):
            for executor, workers in configurations:
                out = os.path.join(scratch, f"{executor.replace(' ', '-')}-{workers}-{round_index}")
                wall, n_jobs = timed_run(out, data_dir, workers, executor, args.seeds, args.methods)
                walls[executor, workers].append(wall)
                print(f"{executor} x {workers}, round {round_index}: {wall:.1f} s for {n_jobs} jobs", flush=True)
    start_up = float(np.mean(start_ups))
    mean = {configuration: float(np.mean(values)) for configuration, values in walls.items()}
    title = ["# The benchmark's jobs on Ray against the local process pool", ""] if not args.append else []
    lines = [
        *title,
        f"## Methods {', '.join(args.methods)}, seeds {', '.join(map(str, args.seeds))}",
        "",
        f"Command: `python benchmarks/bench_ray.py {shlex.join(sys.argv[1:] if argv is None else argv)}`",
        "",
        f"One smoke job list ({CELL[0]} {CELL[1]}, seeds {', '.join(map(str, args.seeds))}, methods "
        f"{', '.join(args.methods)}, both tasks: {n_jobs} jobs from a ready dataset), each configuration into a fresh "
        f"results folder, the {len(configurations)} interleaved, {args.repeats} rounds; this machine's "
        f"{os.cpu_count()} cores, nothing else running. `ray`'s wall time includes starting and stopping its local "
        f"instance ({start_up:.1f} s on average, timed apart)"
        + (
            "; `ray cluster` joins a running one-node cluster (`ray start --head`, outside the timing)."
            if args.cluster
            else "."
        ),
        "",
        "| executor | workers | wall time, s (mean) | rounds, s | speed-up over 1 worker | overhead per job against "
        "the process pool, s (local start-up excluded) |",
        "|---|---|---|---|---|---|",
    ]
    for executor, workers in configurations:
        speed_up = mean[executor, 1] / mean[executor, workers]
        overhead = ""
        if executor != "process":
            own_start_up = start_up if executor == "ray" else 0.0
            overhead = f"{(mean[executor, workers] - own_start_up - mean['process', workers]) / n_jobs:+.2f}"
        rounds = ", ".join(f"{value:.1f}" for value in walls[executor, workers])
        lines.append(f"| {executor} | {workers} | {mean[executor, workers]:.1f} | {rounds} | {speed_up:.2f}x | {overhead} |")
    write_table(lines, args.out, append=args.append)
    return 0


if __name__ == "__main__":
    sys.exit(main())
