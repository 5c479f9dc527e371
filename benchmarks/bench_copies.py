"""
What HiP3's fine-tuned copies earn while they learn, beside what the run deploys: for each online HiP3 job (with
``keep_pool_policies``, the copies act and train every real step after the selection and the kept pool policies act
only when deployed), the copies' training episodes (SB3's ``rollout/ep_rew_mean`` and ``rollout/ep_len_mean``, the
mean over the last 100 episodes, from the job's ``logs/progress.csv``) at learner steps, against the same run's
deployed evaluation return at the last evaluation before (the ``done.json`` records) and who it deployed there.

A copy that earns a small share of the kept policy's return is not deployed, and the online stage then neither
loses nor adds to the pool's score. This reads finished runs' logs (no training); the logs are not committed.

    python benchmarks/bench_copies.py --jobs <results>/midi/jobs/online-hip3-hopper-random-novel-seed0 ... \\
        --out benchmarks/results/copies-midi.md
"""

import argparse
import json
import os
import shlex
import sys

import numpy as np
import pandas as pd
from bench_critic_ascent import write_table

#: Learner steps (after the selection) at which the table reads the logs: the first log row, then these.
STEPS = (1_000, 2_000, 5_000, 10_000, 15_000, 20_000)


def deployed(record: dict) -> str:
    """Who acted in an evaluation: ``kept``, ``copy`` or ``mixed``, from its per-arm step counts."""
    steps = {int(key[3:-6]): value for key, value in record.items() if key.startswith("arm") and key.endswith("_steps")}
    n_kept = len(steps) // 2
    kept = sum(value for arm, value in steps.items() if arm < n_kept)
    copies = sum(value for arm, value in steps.items() if arm >= n_kept)
    return "kept" if copies == 0 else "copy" if kept == 0 else "mixed"


def job_rows(job_dir: str) -> list[str]:
    """The table's rows of one online job folder."""
    with open(os.path.join(job_dir, "done.json")) as file:
        done = json.load(file)
    records = done["records"]
    progress = pd.read_csv(os.path.join(job_dir, "logs", "progress.csv"))
    progress = progress.dropna(subset=["rollout/ep_rew_mean"])
    learner = progress["time/total_timesteps"].to_numpy()
    picks = [0, *(int(np.searchsorted(learner, step)) for step in STEPS if step <= learner[-1]), len(learner) - 1]
    name = os.path.basename(os.path.normpath(job_dir))
    rows = []
    for index in sorted(set(picks)):
        row = progress.iloc[index]
        step = int(row["time/total_timesteps"])
        before = [record for record in records if record["learner_steps"] <= step] or records[:1]
        evaluation = before[-1]
        share = row["rollout/ep_rew_mean"] / evaluation["return"]
        rows.append(
            f"| {name} | {step} | {row['rollout/ep_rew_mean']:.1f} | {row['rollout/ep_len_mean']:.0f} | "
            f"{evaluation['learner_steps']} | {evaluation['return']:.1f} | {deployed(evaluation)} | {share:.2f} |"
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--jobs", nargs="+", required=True, help="online HiP3 job folders (done.json, logs/)")
    parser.add_argument("--out", default=None, help="markdown file to write (default: print)")
    args = parser.parse_args()
    lines = [
        "# What the fine-tuned copies earn while they learn",
        "",
        *__doc__.strip().splitlines()[:-3],
        f"`{shlex.join(['python', *sys.argv])}`",
        "",
        "| job | learner steps | copies' episode return | copies' episode length | last evaluation at | "
        "deployed return | deployed | copies / deployed |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for job_dir in args.jobs:
        lines.extend(job_rows(job_dir))
    write_table(lines, args.out, append=False)


if __name__ == "__main__":
    main()
