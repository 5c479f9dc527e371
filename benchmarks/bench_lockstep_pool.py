"""
Whether the lockstep trainer builds the pool the per-vector trainer builds: HiP3's offline stage at the ``smoke``
preset (Hopper-v4, hip3.yml's values) on 2,000 transitions of D4RL's random recipe (``make_dataset``), seeds 0-2,
with ``pool_trainer="process"`` and ``"batched"``. Each pool policy's (J_r, J_u) are its model-rollout objectives, as
the pool records them; the two ways draw other random numbers, so the comparison is between the ways' spreads over
seeds.

    python benchmarks/bench_lockstep_pool.py --seeds 0 1 2 --out benchmarks/results/lockstep_pool.md
"""

import argparse
import os
import shlex
import sys
import tempfile

import numpy as np
from bench_critic_ascent import write_table

from sb3_hip3.data import make_dataset
from sb3_hip3.hip3 import HiP3
from sb3_hip3.hyperparameters import FACE_KEYS, load_hyperparams


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--preset", default="smoke")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    dataset = make_dataset("Hopper-v4", "random", 2000, seed=0)
    preset = load_hyperparams("hip3", "Hopper-v4", args.preset)
    settings = {key: value for key, value in preset.items() if key not in (*FACE_KEYS, "pool_trainer", "seed", "verbose")}
    lines = [
        "# The pool built alone or in lockstep",
        "",
        f"`{shlex.join(['python', *sys.argv])}`",
        "",
        *__doc__.strip().splitlines()[:-2],
        "",
        "| trainer | seed | policies | mean J_r | mean J_u | J_r range | J_u range |",
        "|---|---|---|---|---|---|---|",
    ]
    means: dict[str, list[np.ndarray]] = {"process": [], "batched": []}
    with tempfile.TemporaryDirectory() as root:
        for seed in args.seeds:
            for trainer in means:
                run_dir = os.path.join(root, f"{trainer}-{seed}")
                hip3 = HiP3("Hopper-v4", run_dir=run_dir, n_jobs=1, pool_trainer=trainer, seed=seed, verbose=0, **settings)
                objectives = hip3.learn_offline(dataset).pool.objectives
                means[trainer].append(objectives.mean(axis=0))
                lines.append(
                    f"| {trainer} | {seed} | {len(objectives)} | {objectives[:, 0].mean():.3f} "
                    f"| {objectives[:, 1].mean():.3f} "
                    f"| {objectives[:, 0].min():.3f} .. {objectives[:, 0].max():.3f} "
                    f"| {objectives[:, 1].min():.3f} .. {objectives[:, 1].max():.3f} |"
                )
                print(lines[-1], flush=True)
    lines += ["", "| trainer | mean J_r over seeds | mean J_u over seeds |", "|---|---|---|"]
    for trainer, values in means.items():
        stacked = np.stack(values)
        lines.append(
            f"| {trainer} | {stacked[:, 0].mean():.3f} ± {stacked[:, 0].std(ddof=1):.3f} "
            f"| {stacked[:, 1].mean():.3f} ± {stacked[:, 1].std(ddof=1):.3f} |"
        )
    write_table(lines, args.out, append=False)


if __name__ == "__main__":
    main()
