"""
Whether training in lockstep changes what MOSAIC learns: the one-step trade-off task (``bench_tradeoff.py``'s: reward
``a + offset``, uncertainty ``2 (a + 1)``, kappa 1, 64 x 64 networks), the optimistic vector (0.9, 0.1) and the
pessimistic (0.1, 0.9), each seed trained both ways: each vector its own ``MOSAIC.learn``, and both vectors in one
``LockstepMOSAIC.learn``. The same seeds give other random draws in lockstep (one network draws for both), so the
comparison is between the two ways' spreads over seeds, not seed by seed.

    python benchmarks/bench_lockstep_tradeoff.py --seeds 0 1 2 --out benchmarks/results/lockstep_tradeoff.md
"""

import argparse
import shlex
import sys
import time

import numpy as np
import torch as th
from bench_critic_ascent import write_table
from bench_tradeoff import VECTORS, tradeoff_mosaic

from sb3_hip3.mosaic import MOSAIC
from sb3_hip3.mosaic.lockstep import LockstepMOSAIC


def action(model: MOSAIC) -> float:
    return float(model.predict(np.zeros((1, 1), dtype=np.float32), deterministic=True)[0].item())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--offsets", type=float, nargs="+", default=[0.0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=8000)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    th.set_num_threads(1)
    lines = [
        "# Lockstep or alone: MOSAIC's reference vectors on the one-step trade-off task",
        "",
        f"`{shlex.join(['python', *sys.argv])}`",
        "",
        *__doc__.strip().splitlines()[:-2],
        "",
        "| rewards | way | v | action per seed | mean ± std | wall s (both vectors, all seeds) |",
        "|---|---|---|---|---|---|",
    ]
    for offset in args.offsets:
        for way in ("alone", "lockstep"):
            actions: dict[tuple[float, float], list[float]] = {vector: [] for vector in VECTORS}
            start = time.perf_counter()
            for seed in args.seeds:
                models = [tradeoff_mosaic(vector, offset, seed) for vector in VECTORS]
                if way == "alone":
                    for model in models:
                        model.learn(args.steps)
                else:
                    LockstepMOSAIC(models).learn(args.steps)
                for vector, model in zip(VECTORS, models):
                    actions[vector].append(action(model))
            seconds = time.perf_counter() - start
            for vector, values in actions.items():
                lines.append(
                    f"| a {offset:+g} | {way} | {vector} | {', '.join(f'{v:.3f}' for v in values)} "
                    f"| {np.mean(values):.3f} ± {np.std(values, ddof=1):.3f} | {seconds:.0f} |"
                )
                print(lines[-1], flush=True)
    write_table(lines, args.out, append=False)


if __name__ == "__main__":
    main()
