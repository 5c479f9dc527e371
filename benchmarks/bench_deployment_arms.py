"""
Who deployment acted with in a benchmark root's HiP3 runs: at each of a few learner steps, the evaluation's
normalized score and the share of its states each arm acted in (``arm<k>_steps``, recorded since session 21). With
``keep_pool_policies`` arm k < K is top-K policy k as kept and arm K + k its fine-tuned copy (``kept k`` / ``copy
k``); a share under 1 % is left out.

Reads the ``done.json`` of the root's online HiP3 jobs run with this checkout's settings (no training); jobs without
arm counts are skipped.

    python benchmarks/bench_deployment_arms.py --root benchmarks/results/mini-ablation-k --preset mini \
        --out benchmarks/results/mini-ablation-k/deployment_arms.md
"""

import argparse
import os

from pool_artifacts import markdown_head

from sb3_hip3.benchmark import Layout
from sb3_hip3.benchmark.store import finished_results

#: Learner steps after the switch whose evaluation is shown (the nearest evaluation at or after each), and the last.
MARKS = (0, 1000, 2000, 5000)


def arm_label(arm: int, n_arms: int) -> str:
    """``kept k`` / ``copy k`` for a kept-policy run's 2K arms (``n_arms`` even), else ``arm k``."""
    if n_arms % 2:
        return f"arm {arm}"
    half = n_arms // 2
    return f"kept {arm}" if arm < half else f"copy {arm - half}"


def shares(record: dict[str, float]) -> str:
    """Each arm's share of the evaluation's states, largest first."""
    counts = {int(key[3:-6]): value for key, value in record.items() if key.startswith("arm") and key.endswith("_steps")}
    total = sum(counts.values())
    ranked = sorted(counts.items(), key=lambda item: -item[1])
    return ", ".join(f"{arm_label(arm, len(counts))} {value / total:.0%}" for arm, value in ranked if value >= 0.01 * total)


def marked(records: list[dict[str, float]]) -> list[dict[str, float]]:
    """The evaluations at (or first after) each of :data:`MARKS` learner steps, and the last one."""
    chosen = []
    for mark in MARKS:
        later = [record for record in records if record["learner_steps"] >= mark]
        if later and later[0] not in chosen:
            chosen.append(later[0])
    if records[-1] not in chosen:
        chosen.append(records[-1])
    return chosen


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--root", required=True, help="a benchmark results root (its jobs/ folder)")
    parser.add_argument("--preset", default="mini", help="the root's preset (whose settings a current job ran with)")
    parser.add_argument("--out", required=True, help="markdown file to write")
    args = parser.parse_args()
    lines = [*markdown_head(f"Who deployment acted with ({os.path.basename(args.root.rstrip('/'))})", __doc__), ""]
    lines += ["| variant | task | seed | learner steps | score | states per arm |", "|---|---|---|---|---|---|"]
    for done in finished_results(Layout(args.root, None, args.preset), "online"):
        job, records = done["job"], done["records"]
        if job["method"] != "hip3" or not records or not any(key.startswith("arm") for key in records[0]):
            continue
        for record in marked(records):
            lines.append(
                f"| {job['variant'] or '(preset)'} | {job['task']} | {job['seed']} | {int(record['learner_steps']):,} | "
                f"{record['normalized_score']:.1f} | {shares(record)} |"
            )
    with open(args.out, "w") as file:
        file.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
