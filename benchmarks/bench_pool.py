"""
HiP3's offline stage built both ways: every reference vector its own MOSAIC (``pool_trainer="process"``, one spawn
process per vector up to ``n_jobs``) or in lockstep as batched networks (``pool_trainer="batched"``, ``n_jobs``
lockstep groups, one process each), on 1 and 2 cores, at each hidden-layer width. The whole stage is timed:
model rollouts, gradient updates, snapshots and their model-rollout scores, checkpoints.

    python benchmarks/bench_pool.py --units 128 256 --cores 1 2 --out benchmarks/results/pool.md

One ensemble, fitted once on 5,000 transitions of D4RL's random recipe (``make_dataset``), serves every run (its
folder is copied into each run's). The figure is the wall time per learner update: the stage's seconds over
(reference vectors x gradient updates per vector), and its ratio to the per-vector pool's on the same cores.
"""

import argparse
import os
import platform
import shlex
import shutil
import sys
import tempfile
import time

import gymnasium as gym
import torch as th

from sb3_hip3.common.io import write_text_atomically
from sb3_hip3.data import make_dataset
from sb3_hip3.dynamics import ProbabilisticEnsemble
from sb3_hip3.hip3 import HiP3

ENV_ID = "Hopper-v4"
#: MBPO's model (7 members, 5 elites, 4 x 200), fitted for 2 epochs: its speed, not its accuracy, is what is timed.
ENSEMBLE_KWARGS = {"n_models": 7, "n_elites": 5, "hidden_sizes": (200, 200, 200, 200)}


def settings(args: argparse.Namespace, units: int) -> dict:
    return {
        "n_reference_vectors": args.vectors,
        "n_global_blocks": args.global_blocks,
        "n_local_blocks": 1,
        "block_steps": args.block_steps,
        "n_offline_policies": 2 * args.vectors,
        "n_online_policies": 1,
        "offline_rollout_batch_size": 50,
        "policy_kwargs": {"net_arch": [units, units]},
        "ensemble_kwargs": ENSEMBLE_KWARGS,
        "seed": 0,
        "device": "cpu",
        "verbose": 0,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--units", type=int, nargs="+", default=[128, 256])
    parser.add_argument("--cores", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--vectors", type=int, default=5, help="reference vectors (Table 6: 5)")
    parser.add_argument("--global-blocks", type=int, default=1)
    parser.add_argument("--block-steps", type=int, default=200, help="gradient updates per block")
    parser.add_argument("--out", default=None, help="markdown file to write (atomically)")
    args = parser.parse_args()

    dataset = make_dataset(ENV_ID, "random", 5000, seed=0)
    updates = args.vectors * (args.global_blocks + 2) * args.block_steps
    rows = []
    with tempfile.TemporaryDirectory() as root:
        template = os.path.join(root, "template")
        env = gym.make(ENV_ID)
        ensemble = ProbabilisticEnsemble(env.observation_space, env.action_space, seed=0, **ENSEMBLE_KWARGS)
        ensemble.fit(dataset, max_epochs=2)
        ensemble.save(os.path.join(template, "model", "ensemble.pt"))
        for units in args.units:
            for cores in args.cores:
                seconds = {}
                for trainer in ("process", "batched"):
                    run_dir = os.path.join(root, f"{trainer}-{units}-{cores}")
                    shutil.copytree(os.path.join(template, "model"), os.path.join(run_dir, "model"))
                    th.set_num_threads(cores)
                    hip3 = HiP3(ENV_ID, run_dir=run_dir, n_jobs=cores, pool_trainer=trainer, **settings(args, units))
                    start = time.perf_counter()
                    hip3.learn_offline(dataset)
                    seconds[trainer] = time.perf_counter() - start
                    th.set_num_threads(1)
                per_update = {trainer: 1000 * value / updates for trainer, value in seconds.items()}
                rows.append(
                    f"| {units} | {cores} | {seconds['process']:.0f} | {seconds['batched']:.0f} "
                    f"| {per_update['process']:.2f} | {per_update['batched']:.2f} "
                    f"| {seconds['batched'] / seconds['process']:.2f}x |"
                )
                print(rows[-1], flush=True)

    lines = [
        "# HiP3's offline stage: each reference vector alone, or all in lockstep",
        "",
        f"Command: `python benchmarks/bench_pool.py {shlex.join(sys.argv[1:])}`",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {th.__version__}, CPU. "
        f"{args.vectors} reference vectors, {args.global_blocks + 2} blocks of {args.block_steps} updates each "
        f"({updates:,} updates in all), 50 model rollouts per step, batch 256, two hidden layers of `units`; the "
        "ensemble 7 x 4 x 200 (MBPO's).",
        "",
        "| units | cores | per-vector pool (s) | lockstep pool (s) | per-vector, ms per learner update "
        "| lockstep, ms per learner update | cost ratio lockstep / per-vector |",
        "|---|---|---|---|---|---|---|",
        *rows,
        "",
        "Per-vector: `n_jobs` = cores spawn processes of one torch thread each (with 1 core, the vectors one after the "
        "other in this process). Lockstep: `n_jobs` = cores lockstep groups (vector i in group i mod n_jobs), each in a "
        "spawn process of one torch thread (with 1 core, one lockstep of all vectors in this process).",
        "",
    ]
    if args.out:
        write_text_atomically(args.out, "\n".join(lines))


if __name__ == "__main__":
    main()
