"""
Gradient updates per second of MOSAIC and of SB3's SAC: same batch (256), same networks (256x256), same data,
same process, for each torch thread setting. The ratio SAC / MOSAIC updates per second is the figure.

    python benchmarks/bench_update.py --threads 1 2 --out benchmarks/results/update.md

MOSAIC is timed in both of its stages: ascent (forced with constraint_threshold=-1), with exact MGDA
(ascent_gram="parameters": two backward passes through actor and critics and one through the actor) and with MGDA-UB
(ascent_gram="actions": two critic-only backward passes and one through the actor), and correction (one backward pass
through actor and critic; forced with constraint_threshold=1.01). All do twice SAC's critic work.
"""

import argparse
import os
import platform
import sys
import time

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure

from sb3_hip3.common.io import write_text_atomically
from sb3_hip3.mosaic import MOSAIC


class RandomTransitionsEnv(gym.Env):
    """Hopper-shaped random transitions with an uncertainty in the info: a data source, not a task."""

    observation_space = spaces.Box(-np.inf, np.inf, (11,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (3,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.normal(size=11).astype(np.float32), {}

    def step(self, action):
        obs = self.np_random.normal(size=11).astype(np.float32)
        terminated = bool(self.np_random.random() < 0.01)
        return obs, float(self.np_random.normal()), terminated, False, {"uncertainty": float(self.np_random.random())}


def updates_per_second(model, gradient_steps: int, batch_size: int, repeats: int) -> float:
    """Best of ``repeats`` timings of ``model.train(gradient_steps)``, in updates per second."""
    model.train(gradient_steps=10, batch_size=batch_size)
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        model.train(gradient_steps=gradient_steps, batch_size=batch_size)
        best = min(best, time.perf_counter() - start)
    return gradient_steps / best


def build(algo: str, buffer_steps: int, **kwargs):
    common = {"batch_size": 256, "learning_starts": buffer_steps, "policy_kwargs": {"net_arch": [256, 256]}, "seed": 0}
    model = algo_class(algo)("MlpPolicy", RandomTransitionsEnv(), device="cpu", **common, **kwargs)
    model.learn(buffer_steps)
    model.set_logger(configure(None, []))
    return model


def algo_class(algo: str):
    return SAC if algo == "sac" else MOSAIC


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--gradient-steps", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--buffer-steps", type=int, default=5000)
    parser.add_argument("--out", default=None, help="markdown file to write (atomically)")
    args = parser.parse_args()

    rows = []
    for threads in args.threads:
        th.set_num_threads(threads)
        models = {
            "SAC": build("sac", args.buffer_steps),
            "MOSAIC ascent": build("mosaic", args.buffer_steps, constraint_threshold=-1.0),
            "MOSAIC ascent MGDA-UB": build("mosaic", args.buffer_steps, constraint_threshold=-1.0, ascent_gram="actions"),
            "MOSAIC correction": build("mosaic", args.buffer_steps, constraint_threshold=1.01),
        }
        # Interleave the timings so that a burst of load on the machine hits every model alike.
        rates: dict[str, float] = {name: 0.0 for name in models}
        for _ in range(args.repeats):
            for name, model in models.items():
                rates[name] = max(rates[name], updates_per_second(model, args.gradient_steps, 256, repeats=1))
        rows.append((threads, rates))
        print(f"threads={threads}: " + ", ".join(f"{name} {rate:.0f} updates/s" for name, rate in rates.items()))

    lines = [
        "# MOSAIC vs SAC: gradient updates per second",
        "",
        "Command: `python " + " ".join(["benchmarks/bench_update.py", *sys.argv[1:]]) + "`",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {th.__version__}, CPU. "
        f"Batch 256, actor and critics 256x256, {args.gradient_steps} updates per timing, best of {args.repeats} "
        "interleaved timings per model.",
        "",
        "| torch threads | SAC (updates/s) | MOSAIC ascent (updates/s) | MOSAIC ascent, MGDA-UB (updates/s) "
        "| MOSAIC correction (updates/s) | cost ratio ascent / SAC | cost ratio ascent MGDA-UB / SAC "
        "| cost ratio correction / SAC |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for threads, rates in rows:
        sac, ascent, correction = rates["SAC"], rates["MOSAIC ascent"], rates["MOSAIC correction"]
        upper_bound = rates["MOSAIC ascent MGDA-UB"]
        lines.append(
            f"| {threads} | {sac:.0f} | {ascent:.0f} | {upper_bound:.0f} | {correction:.0f} | {sac / ascent:.2f}x "
            f"| {sac / upper_bound:.2f}x | {sac / correction:.2f}x |"
        )
    lines += [
        "",
        "A cost ratio is SAC's updates/s over MOSAIC's: how many SAC updates one MOSAIC update costs.",
        "",
    ]
    if args.out:
        write_text_atomically(args.out, "\n".join(lines))


if __name__ == "__main__":
    main()
