"""
What finished online runs score over phases of their online budget: for each online job folder (``done.json``), the
mean normalized score of its evaluations in each window of online steps (``--windows``, half-open ``[start, stop)``;
the last one also takes the final evaluation), its best and final scores, and, for HiP3 with kept pool policies
(per-arm step counts in the records), the evaluations in which a fine-tuned copy acted.

A run's final evaluation is one draw of a learner that swings by tens of points from one evaluation to the next
(midi Hopper medium-replay: MOPO + MBPO 22-64 over its last 15,000 steps, seed 0); the windows say where a run
stood over a phase. This reads finished runs' records (no training).

    python benchmarks/bench_online_phases.py --jobs <results>/midi/jobs/online-mopo_mbpo-hopper-medium-replay-novel-seed0 \\
        ... --out benchmarks/results/online_phases-midi-medium-replay.md
"""

import argparse
import itertools
import json
import os
import shlex
import sys

import numpy as np
from bench_copies import deployed
from bench_critic_ascent import write_table


def job_row(job_dir: str, windows: list[int]) -> str:
    """The table's row of one online job folder."""
    with open(os.path.join(job_dir, "done.json")) as file:
        records = json.load(file)["records"]
    steps = np.array([record["online_steps"] for record in records])
    scores = np.array([record["normalized_score"] for record in records])
    cells = []
    for start, stop in itertools.pairwise(windows):
        inside = (steps >= start) & ((steps < stop) | ((stop == windows[-1]) & (steps == stop)))
        cells.append(f"{scores[inside].mean():.1f}" if inside.any() else "n/a")
    with_arms = [record for record in records if any(key.startswith("arm") for key in record)]
    copies = sum(deployed(record) != "kept" for record in with_arms)
    acted = f"{copies} of {len(with_arms)}" if with_arms else "n/a"
    name = os.path.basename(os.path.normpath(job_dir))
    return f"| {name} | {' | '.join(cells)} | {scores.max():.1f} | {scores[-1]:.1f} | {acted} |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--jobs", nargs="+", required=True, help="online job folders (done.json)")
    parser.add_argument("--windows", type=int, nargs="+", default=[0, 15_000, 30_000], help="window edges, online steps")
    parser.add_argument("--out", default=None, help="markdown file to write (default: print)")
    args = parser.parse_args()
    if len(args.windows) < 2 or any(a >= b for a, b in itertools.pairwise(args.windows)):
        parser.error(f"--windows needs at least two increasing edges, got {args.windows}")
    heads = [f"mean {start:,}-{stop:,}" for start, stop in itertools.pairwise(args.windows)]
    lines = [
        "# Online runs by phase of their budget",
        "",
        *__doc__.strip().splitlines()[:-3],
        f"`{shlex.join(['python', *sys.argv])}`",
        "",
        f"| job | {' | '.join(heads)} | best | final | evaluations a copy acted in |",
        "|---|" + "---|" * (len(heads) + 3),
        *(job_row(job_dir, args.windows) for job_dir in args.jobs),
    ]
    write_table(lines, args.out, append=False)


if __name__ == "__main__":
    main()
