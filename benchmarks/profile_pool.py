"""
Where HiP3's offline stage spends its time, built one way (``pool_trainer="process"``: each reference vector alone,
one after the other in this process; ``"batched"``: all in lockstep): ``cProfile`` of ``learn_offline`` on one torch
thread, at ``bench_pool.py``'s settings (5 reference vectors, 1 global and 1 local block of 200 updates, 128 units,
MBPO's 7 x 4 x 200 ensemble fitted 2 epochs on 5,000 random-recipe transitions). Prints the wall time and the
functions by cumulative and by own time; the functions named in ``pool.md``'s profile table are read from it.

    python benchmarks/profile_pool.py batched
    python benchmarks/profile_pool.py process
"""

import argparse
import cProfile
import os
import pstats
import tempfile
import time

import gymnasium as gym
import torch as th
from bench_pool import ENSEMBLE_KWARGS, ENV_ID

from sb3_hip3.data import make_dataset
from sb3_hip3.dynamics import ProbabilisticEnsemble
from sb3_hip3.hip3 import HiP3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("trainer", choices=("process", "batched"))
    parser.add_argument("--rows", type=int, default=45, help="functions listed per ordering")
    args = parser.parse_args()
    th.set_num_threads(1)
    dataset = make_dataset(ENV_ID, "random", 5000, seed=0)
    with tempfile.TemporaryDirectory() as root:
        env = gym.make(ENV_ID)
        ensemble = ProbabilisticEnsemble(env.observation_space, env.action_space, seed=0, **ENSEMBLE_KWARGS)
        ensemble.fit(dataset, max_epochs=2)
        ensemble.save(os.path.join(root, "model", "ensemble.pt"))
        hip3 = HiP3(
            ENV_ID, run_dir=root, n_jobs=1, pool_trainer=args.trainer, n_reference_vectors=5, n_global_blocks=1,
            n_local_blocks=1, block_steps=200, n_offline_policies=10, n_online_policies=1, offline_rollout_batch_size=50,
            policy_kwargs={"net_arch": [128, 128]}, ensemble_kwargs=ENSEMBLE_KWARGS, seed=0, device="cpu", verbose=0,
        )  # fmt: skip
        profile = cProfile.Profile()
        start = time.perf_counter()
        profile.enable()
        hip3.learn_offline(dataset)
        profile.disable()
        print(f"wall {time.perf_counter() - start:.1f} s")
    stats = pstats.Stats(profile)
    stats.sort_stats("cumulative").print_stats(args.rows)
    stats.sort_stats("tottime").print_stats(args.rows)


if __name__ == "__main__":
    main()
