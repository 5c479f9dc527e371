"""
Each pool policy alone, scored as the benchmark scores a deployed policy: the task's env (``same`` or ``novel``), the
run's evaluation seed, ``n_eval_episodes`` deterministic episodes, the D4RL normalized score. A HiP3 run's
evaluations act with the kept pool policies until a copy is deployed, so a constant evaluation score that equals
one policy's score here names the policy deployment chose (runs before the evaluations' arm counts).

Reads the pools a benchmark run left (no training).

    python benchmarks/bench_pool_scores.py --results benchmarks/results --preset midi --cell hopper-random \\
        --task novel --seeds 0 --out benchmarks/results/pool_scores-midi.md
"""

import argparse

import gymnasium as gym
from bench_critic_ascent import write_table
from pool_artifacts import add_cell_arguments, markdown_head, parse_cell
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_hip3.common.evaluation import evaluation_seed
from sb3_hip3.common.scores import normalized_score
from sb3_hip3.hyperparameters import load_hyperparams


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_cell_arguments(parser)
    parser.add_argument("--task", choices=("same", "novel"), default="same")
    args = parser.parse_args()
    cell = parse_cell(args)
    env_id = cell.env_id
    task_env = cell.task_env_id(args.task)
    n_episodes = int(load_hyperparams("hip3", env_id, preset=args.preset)["n_eval_episodes"])
    title = f"Each pool policy alone, scored as a deployed policy ({args.preset}, {args.cell}, {args.task} task)"
    lines = [
        *markdown_head(title, __doc__),
        "",
        "| seed | policy | v1 | return | normalized score |",
        "|---|---|---|---|---|",
    ]
    for seed in args.seeds:
        env = Monitor(gym.make(task_env))
        for entry, model in cell.policies(seed):
            # As EvaluationCallback: the env reseeded once, the episodes continuing from that RNG state.
            env.reset(seed=evaluation_seed(seed))
            mean_return, _ = evaluate_policy(model, env, n_eval_episodes=n_episodes, deterministic=True)
            score = float(normalized_score(env_id, float(mean_return)))
            lines.append(f"| {seed} | {entry.name} | {entry.reference_vector[0]:.2f} | {mean_return:.0f} | {score:.1f} |")
        env.close()
    write_table(lines, args.out, append=False)


if __name__ == "__main__":
    main()
