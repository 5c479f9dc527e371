"""
Whether the offline critics stay within the returns a policy can earn: HiP3's MOSAIC jobs and MOPO, and MOSAIC with
``bounded_targets``.

``scan`` reads a preset's finished jobs (no training). Per HiP3 reference-vector job: the largest normalized
objectives its log records, turned back into the per-step signal they claim over an episode that never ends,
``x = (J_norm (hi - lo) H + lo H) (1 - gamma)`` with the job's own scale; u_hat = exp(-u / kappa) is at most 1, so
a claimed u_hat above 1 is a critic past anything a policy can earn, whatever the model does, and so is a claimed
r_hat above ``--reward-ceiling`` (Hopper: an expert's 3,600 over 1,000 steps is 3.6 per step; 5 is past any
policy). Beside it the pool's real returns of the job's four snapshots (``pools.csv``). Per MOPO job: its largest
critic loss and its last temperature.

``rerun`` trains recorded jobs again from their ``job.json`` (same model, start states, seed and budget), as
recorded (``plain``) and with MOSAIC's ``bounded_targets`` (``bounded``), and reports the same maxima, the bounded
run's last clipped shares, and each snapshot's (J_r, J_u) by model rollouts and real return (deterministic
episodes on the same task), and the training's seconds (the blocks' own, from the log). The work folder keeps every
run, so an interrupted rerun resumes and a finished one is only scored again.

    python benchmarks/bench_critic_divergence.py scan --artifacts benchmarks/results/midi/artifacts \\
        --pools benchmarks/results/midi/pools.csv --reward-ceiling 5 --out benchmarks/results/critic_divergence-midi.md
    python benchmarks/bench_critic_divergence.py rerun \\
        --job benchmarks/results/midi/artifacts/hopper-random/seed1/hip3-7ac5a4d0/offline/ref1 \\
        --variants plain bounded --work /tmp/critic-divergence \\
        --out benchmarks/results/critic_divergence-midi-rerun.md [--append]
"""

import argparse
import glob
import json
import os
import shlex
import sys
from typing import Any

import numpy as np
import pandas as pd
import torch as th
from bench_critic_ascent import real_return, write_table
from pool_artifacts import recorded_job

from sb3_hip3.hip3.offline import read_job_log, run_reference_vector_job
from sb3_hip3.mosaic import MOSAIC

VARIANTS = {"plain": {}, "bounded": {"bounded_targets": True}}


def claimed_per_step(j_norm: float, bounds: tuple[float, float], horizon: float, gamma: float) -> float:
    """The per-step signal that, held for ever, has the discounted return a normalized objective ``j_norm`` claims."""
    low, high = bounds
    span = high - low if high - low > 1e-8 else 1.0
    return (j_norm * span * horizon + low * horizon) * (1.0 - gamma)


def job_maxima(spec: dict[str, Any], log: pd.DataFrame) -> dict[str, Any]:
    """The log's largest objectives, the per-step signals they claim, and the first update past u_hat = 1."""
    kwargs = spec["mosaic_kwargs"]
    horizon, gamma = kwargs["horizon"], kwargs.get("gamma", 0.99)
    claimed_u = [claimed_per_step(j, kwargs["utility_bounds"], horizon, gamma) for j in log["train/J_u"]]
    past = [int(n) for n, u in zip(log["train/n_updates"], claimed_u) if u > 1.0]
    return {
        "j_r": float(log["train/J_r"].max()),
        "j_u": float(log["train/J_u"].max()),
        "r_claimed": claimed_per_step(float(log["train/J_r"].max()), kwargs["reward_bounds"], horizon, gamma),
        "u_claimed": max(claimed_u),
        "first_past": past[0] if past else None,
        "critic_loss": float(log["train/critic_loss"].max()),
        "alpha_last": float(log["train/ent_coef"].iloc[-1]),
    }


def scan(args: argparse.Namespace) -> list[str]:
    pools = pd.read_csv(args.pools) if args.pools else None
    lines = [
        "| cell | seed | job | v1 | updates | max J_r_norm | max J_u_norm | claimed r_hat per step | claimed u_hat per step "
        "| first update past u_hat = 1 | max critic loss | last alpha | snapshots' real returns |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    past_any = 0
    ceiling = np.inf if args.reward_ceiling is None else args.reward_ceiling
    jobs = sorted(glob.glob(os.path.join(args.artifacts, "*", "seed*", "hip3-*", "offline", "ref*", "job.json")))
    read = 0
    for path in jobs:
        job_dir = os.path.dirname(path)
        cell, seed = path[len(args.artifacts) :].strip(os.sep).split(os.sep)[:2]
        with open(path) as file:
            spec = json.load(file)
        if not os.path.exists(os.path.join(job_dir, "logs", "progress.csv")):
            # A job that has not started (a running benchmark's).
            continue
        log = read_job_log(os.path.join(job_dir, "logs"))
        if "train/J_u" not in log:
            # One that has not finished its first block.
            continue
        found = job_maxima(spec, log)
        read += 1
        past_any += found["first_past"] is not None or found["r_claimed"] > ceiling
        returns = "-"
        if pools is not None:
            family, dataset = cell.split("-", 1)
            rows = pools[
                (pools["env"].str.split("-").str[0].str.lower() == family)
                & (pools["dataset"] == dataset)
                & (pools["seed"] == int(seed[4:]))
                & pools["policy"].str.startswith(f"ref{spec['index']}-")
            ]
            returns = ", ".join(f"{value:.0f}" for value in rows.sort_values("policy")["real_return"])
        lines.append(
            f"| {cell} | {seed[4:]} | ref{spec['index']} | {spec['reference_vector'][0]:.2f} "
            f"| {int(log['train/n_updates'].iloc[-1])} | {found['j_r']:.3g} | {found['j_u']:.3g} "
            f"| {found['r_claimed']:.3g} | {found['u_claimed']:.3g} | {found['first_past'] or '-'} "
            f"| {found['critic_loss']:.3g} | {found['alpha_last']:.2g} | {returns} |"
        )
    claim = "u_hat = 1" if args.reward_ceiling is None else f"u_hat = 1 or r_hat = {args.reward_ceiling:g}"
    lines += ["", f"{past_any} of {read} MOSAIC jobs claim more than {claim} per step at some point.", ""]
    lines += [
        "| cell | seed | MOPO job | updates | max critic loss | last critic loss | last alpha |",
        "|---|---|---|---|---|---|---|",
    ]
    for path in sorted(glob.glob(os.path.join(args.artifacts, "*", "seed*", "mopo_mbpo-*", "logs", "progress.csv"))):
        cell, seed, job = path[len(args.artifacts) :].strip(os.sep).split(os.sep)[:3]
        log = pd.read_csv(path)
        lines.append(
            f"| {cell} | {seed[4:]} | {job} | {int(log['train/n_updates'].iloc[-1])} "
            f"| {log['train/critic_loss'].max():.3g} | {log['train/critic_loss'].iloc[-1]:.3g} "
            f"| {log['train/ent_coef'].iloc[-1]:.3g} |"
        )
    return lines


def rerun_job(job_path: str, variant: str, work: str, episodes: int) -> str:
    cell, seed = os.path.abspath(job_path).split(os.sep)[-5:-3]
    job_dir = os.path.join(work, f"{cell}-{seed}-{os.path.basename(os.path.abspath(job_path))}-{variant}")
    job, spec = recorded_job(job_path, job_dir, VARIANTS[variant])
    records = run_reference_vector_job(job)
    log = read_job_log(os.path.join(job_dir, "logs"))
    found = job_maxima(spec, log)
    clipped = "-"
    if "train/clipped_u" in log:
        clipped = f"{log['train/clipped_r'].iloc[-1]:.2f} / {log['train/clipped_u'].iloc[-1]:.2f}"
    snapshots = []
    for record in records:
        model = MOSAIC.load(record["path"], device="cpu")
        score = real_return(model, spec["env_id"], episodes)
        snapshots.append(f"{record['name']} ({record['objectives'][0]:.0f}, {record['objectives'][1]:.0f}) {score:.0f}")
    return (
        f"| {cell} | {seed[4:]} | ref{spec['index']} | {variant} | {found['j_r']:.3g} | {found['j_u']:.3g} "
        f"| {found['r_claimed']:.3g} | {found['u_claimed']:.3g} | {found['first_past'] or '-'} | {clipped} "
        f"| {found['alpha_last']:.2g} | {'; '.join(snapshots)} | {log['time/time_elapsed'].sum():.0f} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    scan_parser = commands.add_parser("scan", help="read a preset's finished jobs")
    scan_parser.add_argument("--artifacts", required=True, help="a preset's artifacts folder (<cell>/seed<k>/<job>)")
    scan_parser.add_argument("--pools", default=None, help="the preset's pools.csv, for the snapshots' real returns")
    scan_parser.add_argument("--reward-ceiling", type=float, default=None, help="r_hat per step no policy sustains")
    rerun_parser = commands.add_parser("rerun", help="train recorded reference-vector jobs again")
    rerun_parser.add_argument("--job", action="append", required=True, help="a job folder holding job.json; repeatable")
    rerun_parser.add_argument("--variants", nargs="+", choices=sorted(VARIANTS), default=["plain", "bounded"])
    rerun_parser.add_argument("--work", required=True, help="where the reruns' jobs live (kept, so a stop resumes)")
    rerun_parser.add_argument("--episodes", type=int, default=3, help="real episodes per snapshot")
    for sub in (scan_parser, rerun_parser):
        sub.add_argument("--out", default=None)
        sub.add_argument("--append", action="store_true", help="add the rows to --out's text")
    args = parser.parse_args()
    th.set_num_threads(1)
    header = (
        []
        if args.append
        else ["# Offline critics against the returns a policy can earn", "", *__doc__.strip().splitlines()[:-7], ""]
    )
    header += [f"`{shlex.join(['python', *sys.argv])}`", ""]
    if args.command == "scan":
        write_table(header + scan(args), args.out, append=args.append)
        return
    lines = [
        *header,
        "| cell | seed | job | variant | max J_r_norm | max J_u_norm | claimed r_hat per step | claimed u_hat per step "
        "| first update past u_hat = 1 | last clipped share (Q_r / Q_u) | last alpha "
        "| snapshots: (J_r, J_u) by model rollouts, real return | training s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for job_path in args.job:
        for variant in args.variants:
            lines.append(rerun_job(job_path, variant, args.work, args.episodes))
            print(lines[-1], flush=True)
            write_table(lines, args.out, append=args.append)


if __name__ == "__main__":
    main()
