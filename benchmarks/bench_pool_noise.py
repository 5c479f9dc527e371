"""
Is the spread of a pool's real returns the policies' or the evaluation's? ``pools.csv`` scores each pool policy by
the mean of 5 seeded deterministic episodes (``POOL_EPISODES``); on Hopper a policy that falls at step 100 in one
episode and runs to 1,000 in the next makes that mean noisy. Per pool policy of a benchmark's HiP3 pools this
evaluates ``--episodes`` seeded deterministic episodes (the first 5 are ``pools.csv``'s) and reports the mean, the
episodes' standard deviation and the standard error of a 5-episode mean; per seed, the spread of the 5-episode means
across the pool against the mean squared standard error (what evaluation noise alone would give), and the range of
real return within one reference vector's snapshots, measured on the longer evaluation.

Reads the pools a benchmark run left (no training).

    python benchmarks/bench_pool_noise.py --results benchmarks/results --preset mini --cell hopper-random \\
        --seeds 0 1 2 --episodes 20 --out benchmarks/results/pool_noise.md
"""

import argparse

import gymnasium as gym
import numpy as np
from bench_critic_ascent import write_table
from pool_artifacts import add_cell_arguments, markdown_head, parse_cell

from sb3_hip3.benchmark.runners import POOL_EPISODES
from sb3_hip3.common.evaluation import evaluation_seed
from sb3_hip3.hip3 import HiP3


def episode_returns(model: HiP3, env: gym.Env, n_episodes: int, seed: int) -> np.ndarray:
    """(n_episodes,) undiscounted returns of ``model``'s deterministic policy, episode i seeded ``seed + i``."""
    returns = np.zeros(n_episodes)
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + episode)
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            returns[episode] += float(reward)
            done = terminated or truncated
    return returns


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_cell_arguments(parser)
    parser.add_argument("--episodes", type=int, default=20)
    args = parser.parse_args()
    if args.episodes < POOL_EPISODES:
        parser.error(f"--episodes must be at least pools.csv's {POOL_EPISODES}")
    cell = parse_cell(args)
    env = gym.make(cell.env_id)
    lines = [
        *markdown_head(f"Evaluation noise of the pools' real returns ({args.preset}, {args.cell})", __doc__),
        "",
        f"| seed | policy | v1 | mean of {POOL_EPISODES} | mean of {args.episodes} | std per episode | "
        f"SE of a {POOL_EPISODES}-episode mean |",
        "|---|---|---|---|---|---|---|",
    ]
    summary = [
        "",
        f"| seed | std of the {POOL_EPISODES}-episode means across the pool | RMS of their SE | "
        f"real return ({args.episodes} episodes): median range within a vector / pool range |",
        "|---|---|---|---|",
    ]
    for seed in args.seeds:
        first = evaluation_seed(seed)
        assert first is not None
        means, errors, long_means, vectors = [], [], [], []
        for entry, model in cell.policies(seed):
            returns = episode_returns(model, env, args.episodes, first)
            std = float(returns.std(ddof=1))
            means.append(float(returns[:POOL_EPISODES].mean()))
            errors.append(std / np.sqrt(POOL_EPISODES))
            long_means.append(float(returns.mean()))
            # A snapshot is named <vector>-<phase>-<index> (sb3_hip3.hip3.offline).
            vectors.append(entry.name.split("-")[0])
            lines.append(
                f"| {seed} | {entry.name} | {entry.reference_vector[0]:.2f} | {means[-1]:.0f} | {long_means[-1]:.0f} | "
                f"{std:.0f} | {errors[-1]:.0f} |"
            )
        ranges = [np.ptp([m for m, v in zip(long_means, vectors) if v == vector]) for vector in sorted(set(vectors))]
        summary.append(
            f"| {seed} | {np.std(means, ddof=1):.0f} | {np.sqrt(np.mean(np.square(errors))):.0f} | "
            f"{np.median(ranges):.0f} / {np.ptp(long_means):.0f} |"
        )
    env.close()
    write_table(lines + summary, args.out, append=False)


if __name__ == "__main__":
    main()
