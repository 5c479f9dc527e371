"""
What each pool policy does on the task, beside what it scores: its deterministic episodes' return, normalized
score and length, how far the body's root moved forward (``qpos[0]``, metres, the quantity every MuJoCo locomotion
reward pays for), the mean forward speed over the episode and the mean |a| of its actions (the action box is
[-1, 1]). On Hopper and Walker2d every step alive earns ``healthy_reward`` = 1: a policy that balances in place
for the whole 1,000 steps returns ~1,000 (D4RL normalized ~31 on Hopper) with no forward progress.

Reads the pools a benchmark run left (no training); the episodes are seeded as the run's evaluations were.

    python benchmarks/bench_gait.py --results benchmarks/results --preset midi --cell hopper-random --task novel \\
        --seeds 0 1 2 --out benchmarks/results/gait-midi.md
"""

import argparse

import gymnasium as gym
import numpy as np
from bench_critic_ascent import write_table
from pool_artifacts import add_cell_arguments, markdown_head, parse_cell

from sb3_hip3.common.evaluation import evaluation_seed
from sb3_hip3.common.scores import normalized_score


def episode_gait(model, env: gym.Env) -> tuple[float, int, float, float]:
    """One deterministic episode: its return, its length, the root's forward displacement (m) and the mean |a|."""
    observation, _ = env.reset()
    start = float(env.unwrapped.data.qpos[0])
    total, length, magnitude, done = 0.0, 0, 0.0, False
    while not done:
        action, _ = model.predict(observation, deterministic=True)
        observation, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
        length += 1
        magnitude += float(np.abs(action).mean())
        done = terminated or truncated
    return total, length, float(env.unwrapped.data.qpos[0]) - start, magnitude / length


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_cell_arguments(parser)
    parser.add_argument("--task", choices=("same", "novel"), default="same")
    parser.add_argument("--episodes", type=int, default=3)
    args = parser.parse_args()
    cell = parse_cell(args)
    task_env = cell.task_env_id(args.task)
    title = f"What each pool policy does ({args.preset}, {args.cell}, {args.task} task, {args.episodes} episodes each)"
    lines = [
        *markdown_head(title, __doc__),
        "",
        "| seed | policy | v1 | return | normalized score | length | forward (m) | speed (m/s) | mean abs action |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for seed in args.seeds:
        env = gym.make(task_env)
        for entry, model in cell.policies(seed):
            # As EvaluationCallback: the env reseeded once, the episodes continuing from that RNG state.
            env.reset(seed=evaluation_seed(seed))
            episodes = np.array([episode_gait(model, env) for _ in range(args.episodes)])
            total, length, forward, magnitude = episodes.mean(axis=0)
            speed = episodes[:, 2].sum() / (episodes[:, 1].sum() * env.unwrapped.dt)
            score = float(normalized_score(cell.env_id, float(total)))
            lines.append(
                f"| {seed} | {entry.name} | {entry.reference_vector[0]:.2f} | {total:.0f} | {score:.1f} | {length:.0f} "
                f"| {forward:.2f} | {speed:.3f} | {magnitude:.3f} |"
            )
        env.close()
    write_table(lines, args.out, append=False)


if __name__ == "__main__":
    main()
