"""
The top-K selection a benchmark run made (Alg. 1 line 15, ``topk_method="online"``), replayed: the run's HiP3 is
rebuilt from its artifacts (its pool, ensemble and settings), and its selection runs again on the task's env seeded
as the run seeded it, so it plays the same rollouts. Per chosen policy, in the arm order it was given (arm k is
kept policy k with ``keep_pool_policies``): its name, its selection episodes' lengths and returns. The real steps the
selection spent are the run's ``online_steps`` at its first evaluation, which checks the replay. With ``--finalists
F`` the same selection gets HiP3's second stage (``topk_finalists=F``, ``topk_finalist_episodes=R``): what the run
would have chosen with it.

Reads a benchmark run's artifacts (no training).

    python benchmarks/bench_topk_replay.py --results benchmarks/results --preset midi --cell hopper-random \\
        --task novel --seeds 0 --out benchmarks/results/topk_replay-midi.md
"""

import argparse
from typing import Any

import torch as th
from pool_artifacts import Cell, add_cell_arguments, markdown_head, parse_cell

from sb3_hip3.benchmark import Job, Layout
from sb3_hip3.benchmark.runners import build_hip3
from sb3_hip3.data import load_dataset


def same_actor(model: Any, other: Any) -> bool:
    """Whether two SB3 models' actors have the same weights."""
    return all(th.equal(p, q) for p, q in zip(model.policy.actor.parameters(), other.policy.actor.parameters()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    add_cell_arguments(parser)
    parser.add_argument("--task", choices=("same", "novel"), default="novel")
    parser.add_argument("--data-dir", default="/work/shared/datasets", help="the run's datasets (the offline stage reads it)")
    parser.add_argument("--finalists", type=int, default=0, help="F: HiP3's topk_finalists (0: the run's selection)")
    parser.add_argument("--finalist-episodes", type=int, default=2, help="R: HiP3's topk_finalist_episodes")
    args = parser.parse_args()
    th.set_num_threads(1)
    named = parse_cell(args)
    cell = Cell(named.env_id, named.kind, Layout(named.layout.root, args.data_dir, args.preset))
    stage = f", {args.finalists} finalists x {args.finalist_episodes} episodes" if args.finalists else ""
    title = f"The top-K selection replayed ({args.preset}, {args.cell}, {args.task} task{stage})"
    lines = [*markdown_head(title, __doc__), "", "| seed | arm | policy | episode steps | episode returns |"]
    lines.append("|---|---|---|---|---|")
    totals = []
    for seed in args.seeds:
        job = Job("online", "hip3", cell.env_id, cell.kind, seed, task=args.task)
        hip3 = build_hip3(job, cell.layout, args.preset, "cpu")
        hip3.verbose = 0
        hip3.topk_finalists, hip3.topk_finalist_episodes = args.finalists, args.finalist_episodes
        # With the pool in place the offline stage only reloads it.
        hip3.learn_offline(load_dataset(cell.layout.dataset_path(job.env_id, job.dataset), env_id=job.env_id))
        task_env = cell.task_env_id(args.task)
        models, steps, _, rollouts = hip3._select_online_policies(hip3._online_vec_env(task_env))
        assert hip3.pool is not None
        entries = list(hip3.pool)
        for arm, (model, episodes) in enumerate(zip(models, rollouts)):
            name = next(entry.name for entry in entries if same_actor(model, entry.load_model("cpu")))
            lengths = ", ".join(str(len(episode)) for episode in episodes)
            returns = ", ".join(f"{sum(float(t[3][0]) for t in episode):.1f}" for episode in episodes)
            lines.append(f"| {seed} | {arm} | {name} | {lengths} | {returns} |")
        totals.append(f"seed {seed}: {steps:,}")
    lines += ["", f"Real steps the selection spent: {', '.join(totals)}."]
    with open(args.out, "w") as file:
        file.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
