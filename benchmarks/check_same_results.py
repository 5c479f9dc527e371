"""
Whether two revisions of the package compute the same: smoke runs of every method through both faces
(``python -m sb3_hip3.train`` and ``python -m sb3_hip3.benchmark``), each revision in its own clone, compared record
for record. For changes meant to keep behaviour (a refactor): any difference is a bug of the change.

    python benchmarks/check_same_results.py --before 71c1619 --after HEAD --out benchmarks/results/same_results.md

Both revisions get the same locally generated dataset (2,000 random Hopper transitions, seed 0), seed 0, one torch
thread. Compared: every benchmark job's ``done.json`` records and settings hash (the offline pools' tables, the online
evaluations) and every training run's ``evaluations.csv``.
"""

import argparse
import glob
import json
import os
import shlex
import subprocess
import sys
import tempfile

import pandas as pd

from sb3_hip3.common.io import write_text_atomically

TRAIN_ALGOS = ("sac", "mbpo", "mosaic", "mopo_mbpo", "hip3", "ls_pool")
BENCHMARK_METHODS = ("hip3", "sac", "mbpo", "mopo_mbpo", "ls_pool")


def smoke(repo: str, revision: str, out: str, data_dir: str) -> None:
    """Clone ``repo`` at ``revision`` and run every method's smoke run through both faces into ``out``."""
    clone = os.path.join(out, "clone")
    subprocess.run(["git", "clone", "-q", repo, clone], check=True)
    subprocess.run(["git", "-C", clone, "checkout", "-q", revision], check=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    common = ["--data-dir", data_dir]
    for algo in TRAIN_ALGOS:
        command = [sys.executable, "-m", "sb3_hip3.train", "--algo", algo, "--env", "Hopper-v4", "--dataset", "random",
                   "--preset", "smoke", "--seed", "0", "-f", os.path.join(out, "train"), "--n-jobs", "1", "-v", "0",
                   *common]  # fmt: skip
        subprocess.run(command, cwd=clone, env=env, check=True, capture_output=True)
    command = [sys.executable, "-m", "sb3_hip3.benchmark", "--preset", "smoke", "--only", "hopper-random", "--seeds", "0",
               "--tasks", "same", "--methods", *BENCHMARK_METHODS, "--out", os.path.join(out, "bench"), "--jobs", "1",
               *common]  # fmt: skip
    subprocess.run(command, cwd=clone, env=env, check=True, capture_output=True)


def compare(before: str, after: str) -> list[tuple[str, int, bool]]:
    """(run, records, equal) for every benchmark job and every training run of ``before``."""
    rows = []
    for path in sorted(glob.glob(os.path.join(before, "bench", "*", "jobs", "*", "done.json"))):
        other = os.path.join(after, os.path.relpath(path, before))
        a, b = (json.load(open(p)) for p in (path, other))
        same = a["records"] == b["records"] and a["settings_hash"] == b["settings_hash"]
        rows.append((f"benchmark {os.path.basename(os.path.dirname(path))}", len(a["records"]), same))
    for path in sorted(glob.glob(os.path.join(before, "train", "*", "*", "evaluations.csv"))):
        other = os.path.join(after, os.path.relpath(path, before))
        a, b = pd.read_csv(path), pd.read_csv(other)
        rows.append((f"train {os.path.relpath(os.path.dirname(path), os.path.join(before, 'train'))}", len(a), a.equals(b)))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--before", required=True, help="git revision of the reference")
    parser.add_argument("--after", default="HEAD", help="git revision to check")
    parser.add_argument("--repo", default=".", help="the git checkout to clone")
    parser.add_argument("--out", default=None, help="markdown file for the table")
    args = parser.parse_args()
    repo = os.path.abspath(args.repo)
    revisions = {
        name: subprocess.run(
            ["git", "-C", repo, "rev-parse", "--short", rev], check=True, capture_output=True, text=True
        ).stdout.strip()
        for name, rev in (("before", args.before), ("after", args.after))
    }
    with tempfile.TemporaryDirectory(prefix="same-results-") as work:
        data_dir = os.path.join(work, "data")
        os.makedirs(data_dir)
        # The dataset is made once, by the current checkout, so both revisions read the same file.
        from sb3_hip3.data import make_dataset

        make_dataset("Hopper-v4", "random", 2_000, seed=0).save(os.path.join(data_dir, "hopper-random.npz"))
        for name, revision in revisions.items():
            smoke(repo, revision, os.path.join(work, name), data_dir)
        rows = compare(os.path.join(work, "before"), os.path.join(work, "after"))
    lines = [
        f"# The same results at {revisions['after']} as at {revisions['before']}",
        "",
        f"`{shlex.join(['python', *sys.argv])}`",
        "",
        "| run | records | equal |",
        "|---|---|---|",
        *(f"| {run} | {n} | {'yes' if same else 'NO'} |" for run, n, same in rows),
        "",
        f"{sum(not same for _, _, same in rows)} of {len(rows)} runs differ.",
    ]
    print("\n".join(lines))
    if args.out:
        write_text_atomically(args.out, "\n".join(lines) + "\n")
    if any(not same for _, _, same in rows):
        sys.exit(1)


if __name__ == "__main__":
    main()
