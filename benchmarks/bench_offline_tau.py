"""
Which target-network rate MOSAIC's critics stand on a scaled-down offline budget: one HiP3 reference-vector job rerun
with several ``tau``, everything else as the job recorded (its ``job.json``).

Table 6 gives each reference vector 200,000 updates at tau = 0.005 (about 10 target time constants
``1 / (tau (1 - gamma))``); `mini` gives 4,000, so the plain rescaling would be tau = 0.25. The columns are the last
logged normalized objectives and critic losses, and the two snapshots' (J_r, J_u) by model rollouts (sums over
``model_eval_horizon`` steps). A critic that diverges shows J_norm and its loss growing without bound; on Hopper
(r_hat at most ~1.1 per step, gamma 0.99) a ``Q_r`` above ~110 (J_r_norm above ~5.7 with the job's scale) is more
than any policy can earn.

    python benchmarks/bench_offline_tau.py --job <run_dir>/offline/ref4 --taus 0.005 0.02 0.05 0.1 0.25 \\
        --out benchmarks/results/offline_tau.md [--append]
"""

import argparse
import os
import shlex
import sys
import tempfile
import time

import pandas as pd
import torch as th
from bench_critic_ascent import write_table
from pool_artifacts import recorded_job

from sb3_hip3.hip3.offline import run_reference_vector_job


def run(job_path: str, tau: float) -> str:
    with tempfile.TemporaryDirectory(prefix="tau-") as job_dir:
        job, spec = recorded_job(job_path, job_dir, {"tau": tau})
        start = time.perf_counter()
        records = run_reference_vector_job(job)
        logs = pd.read_csv(os.path.join(job_dir, "logs", "progress.csv")).iloc[-1]
    snapshots = "; ".join(f"{r['name']} ({r['objectives'][0]:.1f}, {r['objectives'][1]:.1f})" for r in records)
    return (
        f"| {spec['reference_vector'][0]:.2f}, {spec['reference_vector'][1]:.2f} | {tau:g} | {logs['train/J_r']:.3g} "
        f"| {logs['train/J_u']:.3g} | {logs['train/critic_loss']:.3g} | {logs['train/critic_u_loss']:.3g} | {snapshots} "
        f"| {time.perf_counter() - start:.0f} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--job", required=True, help="a reference-vector job folder (holding job.json) of a HiP3 run")
    parser.add_argument("--taus", type=float, nargs="+", default=[0.005, 0.02, 0.05, 0.1, 0.25])
    parser.add_argument("--out", default=None)
    parser.add_argument("--append", action="store_true", help="add the rows to --out's table")
    args = parser.parse_args()
    th.set_num_threads(1)
    lines = [] if args.append else [
        "# MOSAIC's offline target-network rate on the mini budget",
        "",
        *__doc__.strip().splitlines()[:-3],
        f"`{shlex.join(['python', *sys.argv])}`",
        "",
        "| v | tau | J_r_norm | J_u_norm | critic loss | Q_u loss | snapshots (J_r, J_u) by model rollouts | wall s |",
        "|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for tau in args.taus:
        lines.append(run(args.job, tau))
        print(lines[-1], flush=True)
    write_table(lines, args.out, append=args.append)


if __name__ == "__main__":
    main()
