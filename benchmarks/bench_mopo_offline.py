"""
Is the MOPO baseline's offline stage sound? MOPO's offline stage exactly as the benchmark runs it (its settings, the
benchmark's ensembles and datasets), as it is and with one change at a time, measured the same way.

SB3's SAC, MOPO's learner, has soft-Q targets ``r + gamma (Q' - alpha log pi)`` and no bound on its tuned alpha;
HiP3's MOSAIC bounds alpha by Table 6's 1.0. Per variant and seed: the temperature and the critic loss over the run
(SB3's log), the critic's value of the first real state ``Q(s0)`` next to the real discounted return it estimates
(``critic_at_start``; MOPO's critic also counts the penalty and the entropy bonus, so only its order of magnitude is
comparable), and the policy's real same-task return and normalized score (5 seeded deterministic episodes, the
benchmark's evaluation seeds). Runs resume: a finished variant's ``mopo.zip`` is read again.

    python benchmarks/bench_mopo_offline.py --results benchmarks/results --data-dir ../shared/datasets \\
        --preset mini --cell hopper-random --seeds 0 1 2 --work /tmp/mopo-offline \\
        --out benchmarks/results/mopo_offline.md [--append]
"""

import argparse
import os
import shlex
import sys
from typing import Any

import gymnasium as gym
import numpy as np
import pandas as pd
import torch as th
from bench_critic_ascent import write_table

from sb3_hip3.baselines import MOPO
from sb3_hip3.benchmark import FAMILY_ENV_IDS, Job, Layout
from sb3_hip3.benchmark.runners import mopo_training_kwargs
from sb3_hip3.benchmark.settings import method_settings, offline_updates
from sb3_hip3.common.evaluation import evaluation_seed
from sb3_hip3.common.io import atomic_path, save_atomically
from sb3_hip3.common.scores import normalized_score
from sb3_hip3.data import load_dataset
from sb3_hip3.hip3.diagnostics import critic_at_start
from sb3_hip3.recipes import train_mopo

#: Variant name -> the arguments that replace the benchmark's: ``train_mopo``'s own (lambda, h), else MOPO's / SAC's.
VARIANTS: dict[str, dict[str, Any]] = {
    "benchmark": {},
    "alpha <= 1": {"max_ent_coef": 1.0},
    "tau = 0.005": {"tau": 0.005},
    "alpha <= 1, tau = 0.005": {"max_ent_coef": 1.0, "tau": 0.005},
    # MOPO's own code (tianheyu927/mopo): 5 % of every batch from the dataset, whose terminations anchor the critic.
    "real data 5 %": {"real_ratio": 0.05},
    "lambda x 5": {"penalty_coef": 5.0},
    # MOPO's code at this budget: its 256 x 256 networks, tau 0.005 and 5 % real data.
    "256 units, tau = 0.005, real data 5 %": {"policy_kwargs": {"net_arch": [256, 256]}, "tau": 0.005, "real_ratio": 0.05},
}
TRAIN_MOPO_KEYS = ("penalty_coef", "rollout_length", "updates")
EPISODES = 5


def train_variant(job: Job, layout: Layout, preset: str, changes: dict[str, Any], run_dir: str) -> MOPO:
    """MOPO's offline stage of ``job`` with ``changes`` to its arguments; read back when already trained."""
    path = os.path.join(run_dir, "mopo.zip")
    if os.path.exists(path):
        return MOPO.load(path, device="cpu")
    dataset = load_dataset(layout.dataset_path(job.env_id, job.dataset), env_id=job.env_id)
    kwargs = mopo_training_kwargs(job, layout, preset, dataset)
    kwargs.update({key: value for key, value in changes.items() if key in TRAIN_MOPO_KEYS})
    sac_changes = {key: value for key, value in changes.items() if key not in TRAIN_MOPO_KEYS}
    kwargs["sac_kwargs"] = {**kwargs["sac_kwargs"], **sac_changes}
    kwargs["log_dir"] = os.path.join(run_dir, "logs")
    mopo = train_mopo(**kwargs)
    save_atomically(mopo, path)
    return mopo


def variant_row(mopo: MOPO, env_id: str, seed: int, run_dir: str) -> dict[str, float]:
    """The temperature and critic loss over the run (from its log), the critic at the first state, the real return."""
    log = pd.read_csv(os.path.join(run_dir, "logs", "progress.csv"))
    start = critic_at_start(mopo, gym.make(env_id), EPISODES, mopo.gamma, evaluation_seed(seed))
    return {
        "alpha_max": float(log["train/ent_coef"].max()),
        "alpha_last": float(log["train/ent_coef"].iloc[-1]),
        "critic_loss_last": float(log["train/critic_loss"].iloc[-1]),
        "q_s0": start["q_r_s0"],
        "discounted_return": start["discounted_return"],
        "real_return": start["real_return"],
        "score": float(normalized_score(env_id, start["real_return"])),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", required=True, help="the benchmark results folder that holds <preset>/")
    parser.add_argument("--data-dir", required=True, help="the benchmark's --data-dir (ready datasets)")
    parser.add_argument("--preset", default="mini")
    parser.add_argument("--cell", default="hopper-random")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--updates", type=int, default=None, help="a shorter run than the preset's offline budget")
    parser.add_argument("--work", required=True, help="folder of the variants' runs (resumed when there)")
    parser.add_argument("--out", default=None)
    parser.add_argument("--append", action="store_true", help="add this run's table to --out (and its rows to the csv)")
    args = parser.parse_args()
    th.set_num_threads(1)
    family, dataset_kind = args.cell.split("-", 1)
    env_id = FAMILY_ENV_IDS[family]
    layout = Layout(os.path.join(args.results, args.preset), args.data_dir, args.preset)
    rows = []
    for seed in args.seeds:
        job = Job("offline", "mopo_mbpo", env_id, dataset_kind, seed)
        for name in args.variants:
            budget = "" if args.updates is None else f"-{args.updates}"
            folder = "".join(char for char in name if char.isalnum() or char in "=.") + budget
            run_dir = os.path.join(args.work, args.preset, args.cell, folder, f"seed{seed}")
            changes = VARIANTS[name] if args.updates is None else {**VARIANTS[name], "updates": args.updates}
            mopo = train_variant(job, layout, args.preset, changes, run_dir)
            updates = changes.get("updates", offline_updates(method_settings(job, args.preset)))
            rows.append({"variant": name, "seed": seed, "updates": updates, **variant_row(mopo, env_id, seed, run_dir)})
            print(rows[-1], flush=True)
    table = pd.DataFrame(rows)
    command = "python " + " ".join(shlex.quote(arg) for arg in sys.argv)
    lines = [
        f"# MOPO's offline stage, {args.preset} {args.cell}, {rows[0]['updates']:,} updates: the benchmark's settings "
        "and one change at a time",
        "",
        f"`{command}`",
        "",
        "Per seed: alpha (max over the run, last), SB3's last logged critic loss, the critic's Q(s0) and the real",
        f"discounted return it estimates, the real return and normalized score ({EPISODES} seeded deterministic",
        "episodes, same task).",
        "",
        "| variant | seed | alpha max | alpha last | critic loss | Q(s0) | discounted return | real return | score |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['variant']} | {row['seed']} | {row['alpha_max']:.3g} | {row['alpha_last']:.3g} | "
            f"{row['critic_loss_last']:.3g} | {row['q_s0']:.4g} | {row['discounted_return']:.1f} | "
            f"{row['real_return']:.1f} | {row['score']:.1f} |"
        )
    means = table.groupby("variant", sort=False)[["score", "real_return"]].agg(["mean", "std"])
    lines += ["", "| variant | score mean | score std | seeds |", "|---|---|---|---|"]
    for name in args.variants:
        score = means.loc[name, "score"]
        lines.append(f"| {name} | {score['mean']:.1f} | {np.nan_to_num(score['std']):.1f} | {len(args.seeds)} |")
    write_table(lines, args.out, append=args.append)
    if args.out is not None:
        csv_path = os.path.splitext(args.out)[0] + ".csv"
        if args.append and os.path.exists(csv_path):
            table = pd.concat([pd.read_csv(csv_path), table], ignore_index=True)
        with atomic_path(csv_path) as tmp:
            table.to_csv(tmp, index=False)


if __name__ == "__main__":
    main()
