"""
Behaviour cloning as a pool policy's initialization (HiP3's ``bc_steps``): which loss fits the dataset's actions.

For each ready dataset, an SB3 SAC actor of the preset's size is cloned two ways from the same initialization:
least squares on the mean action ``tanh(mu(s))`` (what :func:`sb3_hip3.common.behaviour_cloning.behaviour_clone`
does) and maximum likelihood of SB3's squashed Gaussian (dataset actions pulled 1e-3 inside the box, where the
likelihood is finite). After each number of steps: the mean squared error of the deterministic action against the
dataset's, and the policy's mean standard deviation before the squashing, on 5,000 held-out rows.

    python benchmarks/bench_behaviour_cloning.py --data-dir ../shared/datasets --out benchmarks/results/behaviour_cloning.md
"""

import argparse
import os
import shlex
import sys
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC

from sb3_hip3.benchmark import FAMILY_ENV_IDS
from sb3_hip3.common.behaviour_cloning import behaviour_clone
from sb3_hip3.common.io import write_text_atomically
from sb3_hip3.data import load_dataset

HELD_OUT = 5000


def _likelihood_clone(model: SAC, observations: np.ndarray, actions: np.ndarray, n_steps: int, seed: int) -> None:
    """The alternative: maximum likelihood of the squashed Gaussian, the same optimizer and batches."""
    rng = np.random.default_rng(seed)
    states = th.as_tensor(observations)
    targets = th.as_tensor(np.clip(actions, -1 + 1e-3, 1 - 1e-3), dtype=th.float32)
    optimizer = th.optim.Adam(model.actor.parameters(), lr=3e-4)
    for _ in range(n_steps):
        rows = th.as_tensor(rng.integers(len(states), size=256))
        mean, log_std, _ = model.actor.get_action_dist_params(states[rows])
        loss = -model.actor.action_dist.proba_distribution(mean, log_std).log_prob(targets[rows]).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()


def _fit(model: SAC, observations: np.ndarray, actions: np.ndarray) -> tuple[float, float]:
    with th.no_grad():
        mean, log_std, _ = model.actor.get_action_dist_params(th.as_tensor(observations))
    return float(((th.tanh(mean).numpy() - actions) ** 2).mean()), float(log_std.exp().mean())


def measure(name: str, data_dir: str, steps: list[int], net: int) -> list[str]:
    dataset = load_dataset(os.path.join(data_dir, f"{name}.npz"))
    env = gym.make(FAMILY_ENV_IDS[name.split("-", 1)[0]])
    order = np.random.default_rng(0).permutation(len(dataset))
    train, held_out = order[HELD_OUT:], order[:HELD_OUT]
    lines = []
    for loss in ("least squares", "likelihood"):
        model = SAC("MlpPolicy", env, policy_kwargs={"net_arch": [net, net]}, seed=0, device="cpu")
        actions = np.clip(model.policy.scale_action(dataset.actions), -1, 1).astype(np.float32)
        done, start = 0, time.perf_counter()
        for total in steps:
            chunk = total - done
            if loss == "least squares":
                behaviour_clone(model.actor, dataset.observations[train], actions[train], chunk, seed=total)
            else:
                _likelihood_clone(model, dataset.observations[train], actions[train], chunk, seed=total)
            done = total
            error, std = _fit(model, dataset.observations[held_out], actions[held_out])
            lines.append(f"| {name} | {loss} | {total} | {error:.4f} | {std:.3f} | {time.perf_counter() - start:.0f} |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data-dir", required=True)
    parser.add_argument("--datasets", nargs="+", default=["hopper-random", "hopper-medium-replay"])
    parser.add_argument("--steps", type=int, nargs="+", default=[1000, 5000, 10000, 20000])
    parser.add_argument("--net", type=int, default=128, help="hidden units per layer (mini, midi: 128)")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    th.set_num_threads(1)
    lines = [
        "# Behaviour cloning: which loss fits a dataset's actions",
        "",
        f"`{shlex.join(['python', *sys.argv])}`",
        "",
        f"SB3 SAC actor ({args.net}x{args.net}, seed 0), Adam 3e-4, batch 256; on {HELD_OUT:,} held-out rows: the mean",
        "squared error of the deterministic action tanh(mu(s)) against the dataset's (the box's units) and the mean",
        "standard deviation of the Gaussian before the squashing. Least squares is `behaviour_clone` (HiP3's `bc_steps`);",
        "the likelihood is the squashed Gaussian's, the dataset's actions pulled 1e-3 inside the box.",
        "",
        "| dataset | loss | steps | squared error | std | wall s |",
        "|---|---|---|---|---|---|",
    ]
    for name in args.datasets:
        lines += measure(name, args.data_dir, sorted(args.steps), args.net)
        print("\n".join(lines[-2 * len(args.steps) :]), flush=True)
    if args.out:
        write_text_atomically(args.out, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
