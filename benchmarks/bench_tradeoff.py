"""
Whether MOSAIC's reference vectors steer for any sign of the rewards: the one-step trade-off task.

Reward ``a + offset`` for the action a in [-1, 1], uncertainty ``u = 2 (a + 1)``, kappa 1: every action is
Pareto-optimal, optimism wants a = 1 and pessimism a = -1. MOSAIC is given nothing about the objectives' scale (it
estimates it from its replay buffer) and trains the optimistic vector (0.9, 0.1) and the pessimistic (0.1, 0.9) for
``--steps`` steps with 64 x 64 networks and seed 0. The steering works when the optimist's deterministic action
exceeds the pessimist's by more than 0.5 for every offset; ``J_r, J_u`` are the last logged normalized objectives.

    python benchmarks/bench_tradeoff.py --out benchmarks/results/tradeoff.md
"""

import argparse
import shlex
import sys
import time

import numpy as np
import torch as th
from bench_critic_ascent import write_table

from sb3_hip3.envs.tradeoff import OneStepTradeoffEnv
from sb3_hip3.mosaic import MOSAIC

VECTORS = ((0.9, 0.1), (0.1, 0.9))


def tradeoff_mosaic(vector: tuple[float, float], offset: float, seed: int) -> MOSAIC:
    """MOSAIC toward ``vector`` on the trade-off task with rewards ``a + offset``, told nothing of their scale."""
    return MOSAIC(
        "MlpPolicy",
        OneStepTradeoffEnv(reward_offset=offset, uncertainty_slope=2.0),
        reference_vector=vector,
        kappa=1.0,
        policy_kwargs={"net_arch": [64, 64]},
        seed=seed,
        device="cpu",
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--offsets", type=float, nargs="+", default=[0.0, -1.0, 1.0])
    parser.add_argument("--steps", type=int, default=8000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    th.set_num_threads(1)
    lines = [
        "# Reference vectors on the one-step trade-off task",
        "",
        f"`{shlex.join(['python', *sys.argv])}`",
        "",
        *__doc__.strip().splitlines()[:-2],
        "| rewards | v | action | J_r | J_u | ascent share (last log) | optimist - pessimist | wall s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for offset in args.offsets:
        actions = {}
        for vector in VECTORS:
            start = time.perf_counter()
            model = tradeoff_mosaic(vector, offset, args.seed)
            model.learn(args.steps)
            actions[vector] = model.predict(np.zeros((1, 1), dtype=np.float32), deterministic=True)[0].item()
            logged = model.logger.name_to_value
            gap = f"{actions[VECTORS[0]] - actions[VECTORS[1]]:.3f}" if len(actions) == 2 else ""
            lines.append(
                f"| a {offset:+g} | {vector} | {actions[vector]:.3f} | {logged['train/J_r']:.3f} | {logged['train/J_u']:.3f} "
                f"| {logged['train/stage']:.2f} | {gap} | {time.perf_counter() - start:.0f} |"
            )
            print(lines[-1], flush=True)
    write_table(lines, args.out, append=False)


if __name__ == "__main__":
    main()
