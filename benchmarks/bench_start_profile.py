"""
What an offline start is at the switch, for the starts of ``bench_online_swap.py`` (``mopo``, ``hip3:<name>``): the
policy's log-std at a reset state, its mean return per stochastic and per deterministic episode, and its critic's
value of the first state (``Q(s0)``, the twin minimum at the deterministic action) against the episode's real
discounted return ``G0``, and what those deterministic episodes do (their length and how far the body's root moves
forward, metres), on the cell's task and on its novel variant.

Reads a benchmark run's artifacts (no training); ``--ablation`` / ``--variant`` read an ablation variant's pools.
Episodes seeded from 100 (return) and 200 (Q against G).

    python benchmarks/bench_start_profile.py --results benchmarks/results --preset midi --cell hopper-medium-replay \\
        --seeds 0 --starts mopo hip3:ref2-plus-0 --episodes 5 \\
        --out benchmarks/results/start_profile-midi-medium-replay.md
"""

import argparse
import dataclasses
import os

import gymnasium as gym
import numpy as np
import torch as th
from bench_critic_ascent import write_table
from bench_online_swap import load_start
from pool_artifacts import add_cell_arguments, markdown_head, parse_cell
from stable_baselines3 import SAC
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import sb3_hip3.envs  # noqa: F401  (registers the novel ids)
from sb3_hip3.benchmark import ABLATIONS, results_folder


def value_against_return(model: SAC, env: gym.Env, n_episodes: int, gamma: float) -> tuple[float, float, float, float]:
    """
    Over deterministic episodes from s0: the mean ``Q(s0, mu(s0))``, the mean real discounted return, the mean
    episode length (steps) and the mean forward displacement of the body's root (``qpos[0]``, metres).
    """
    values, returns, lengths, displacements = [], [], [], []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=200 + episode)
        first, rewards, done = obs, [], False
        start = float(env.unwrapped.data.qpos[0])
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            rewards.append(float(reward))
            done = terminated or truncated
        returns.append(float(np.sum(np.asarray(rewards) * gamma ** np.arange(len(rewards)))))
        lengths.append(len(rewards))
        displacements.append(float(env.unwrapped.data.qpos[0]) - start)
        with th.no_grad():
            state, _ = model.policy.obs_to_tensor(first)
            action = model.actor(state, deterministic=True)
            values.append(float(th.min(*model.critic(state, action)).item()))
    return float(np.mean(values)), float(np.mean(returns)), float(np.mean(lengths)), float(np.mean(displacements))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_cell_arguments(parser)
    parser.add_argument("--starts", nargs="+", required=True)
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--ablation", choices=sorted(ABLATIONS), help="read the pools of this ablation's --variant")
    parser.add_argument("--variant", help="with --ablation: the variant whose pools the hip3 starts name")
    args = parser.parse_args()
    if (args.ablation is None) != (args.variant is None):
        parser.error("--ablation and --variant go together")
    th.set_num_threads(1)
    root = os.path.basename(results_folder(args.results, args.preset, args.ablation))
    cell = parse_cell(args, root)
    if args.ablation is not None:
        cell = dataclasses.replace(cell, overrides=tuple(ABLATIONS[args.ablation][args.variant].items()))
    title = f"Offline starts at the switch ({root}, {args.cell})"
    lines = [
        *markdown_head(title, __doc__),
        "",
        "| seed | start | task | log-std at a reset state | stochastic return | deterministic return | Q(s0) | G0 "
        "| episode length | forward displacement (m) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for seed in args.seeds:
        for start in args.starts:
            model = load_start(cell, seed, start)
            for task in ("same", "novel"):
                env = Monitor(gym.make(cell.task_env_id(task)))
                state, _ = model.policy.obs_to_tensor(env.reset(seed=1)[0])
                with th.no_grad():
                    _, log_std, _ = model.actor.get_action_dist_params(state)
                scores = []
                for deterministic in (False, True):
                    env.reset(seed=100)
                    mean_return, _ = evaluate_policy(model, env, args.episodes, deterministic=deterministic)
                    scores.append(float(mean_return))
                value, discounted, length, displacement = value_against_return(model, env, min(args.episodes, 3), model.gamma)
                log_stds = ", ".join(f"{x:.2f}" for x in log_std[0].tolist())
                lines.append(
                    f"| {seed} | {start} | {task} | {log_stds} | {scores[0]:.0f} | {scores[1]:.0f} | {value:.1f} | "
                    f"{discounted:.1f} | {length:.0f} | {displacement:.2f} |"
                )
    write_table(lines, args.out, append=False)


if __name__ == "__main__":
    main()
