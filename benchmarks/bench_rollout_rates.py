"""
Does a reference vector steer what a policy does per model step, or only how long it lasts? Issue #11's criterion
reads Spearman(v1, J_r) with J_r the model-rollout return of ``pools.csv``: an undiscounted sum over at most
``model_eval_horizon`` model steps. On a terminating task a policy that stays up longer earns more of both r_hat and
u_hat, so that sum mixes the trade-off with survival. Per pool policy of a benchmark's HiP3 pools this rolls the
policy out again in its vector's own evaluation model env (the job's ensemble, start states, horizon, kappa and
seed, as the pool was scored; ``--rollouts`` episodes, the job's own number by default) and splits each episode's
return into its length and the mean r_hat and u_hat per step. Per seed: the Spearman rank correlation of v1 with J_r
(with the job's settings it is ``pools.csv``'s), with the episode length, with r_hat per step and with u_hat per step
(a vector that steers the trade-off per step gives a positive r_hat rate and a negative u_hat rate correlation).

Reads the pools a benchmark run left (no training); ``--ablation`` / ``--variant`` read an ablation's variant.

    python benchmarks/bench_rollout_rates.py --results benchmarks/results --preset midi --cell hopper-random \\
        --seeds 0 1 2 --out benchmarks/results/rollout_rates-midi.md
"""

import argparse
import json
import os

import numpy as np
import pandas as pd
from bench_critic_ascent import write_table
from pool_artifacts import Cell, add_cell_arguments, markdown_head, parse_cell

from sb3_hip3.benchmark import ABLATIONS, results_folder
from sb3_hip3.dynamics import ModelEnvVecEnv, ProbabilisticEnsemble
from sb3_hip3.dynamics.rollouts import model_rollout_episodes
from sb3_hip3.hip3 import HiP3, ParetoPool


def pool_rates(offline_dir: str, n_rollouts: int | None) -> pd.DataFrame:
    """
    One row per pool policy of the HiP3 offline folder ``offline_dir``: its v1, J_r and J_u (means of the episodes'
    sums), the mean episode length in model steps, and r_hat and u_hat per model step (sums over lengths, pooled
    over the episodes).
    """
    ensemble = ProbabilisticEnsemble.load(os.path.join(offline_dir, "model", "ensemble.pt"), device="cpu")
    start_states = np.load(os.path.join(offline_dir, "model", "start_states.npy"))
    rows = []
    for entry in ParetoPool.load(os.path.join(offline_dir, "pool.zip")):
        # A snapshot is named <vector>-<phase>-<index> (sb3_hip3.hip3.offline); its vector's job holds the settings.
        with open(os.path.join(offline_dir, "offline", entry.name.split("-")[0], "job.json")) as file:
            job = json.load(file)
        env = ModelEnvVecEnv(
            ensemble,
            start_states,
            env_id=job["env_id"],
            horizon=job["model_eval_horizon"],
            n_envs=n_rollouts or job["n_model_eval_rollouts"],
            seed=None if job["seed"] is None else job["seed"] + 1,
        )
        model = entry.load_model("cpu", HiP3.pool_algorithm)
        episodes = model_rollout_episodes(model, env, kappa=job["mosaic_kwargs"]["kappa"])
        steps = episodes[:, 2].sum()
        rows.append(
            {
                "policy": entry.name, "v1": float(entry.reference_vector[0]), "J_r": episodes[:, 0].mean(),
                "J_u": episodes[:, 1].mean(), "length": episodes[:, 2].mean(), "r_rate": episodes[:, 0].sum() / steps,
                "u_rate": episodes[:, 1].sum() / steps, "horizon": job["model_eval_horizon"],
            }
        )  # fmt: skip
    return pd.DataFrame(rows)


def rates_tables(
    cell: Cell, seeds: list[int], method: str, overrides: tuple[tuple[str, object], ...], n_rollouts: int | None
) -> list[str]:
    """The per-policy table and the per-seed rank correlations of one method (``hip3`` or ``hip3[variant]``)."""
    episodes = "the jobs' own number of" if n_rollouts is None else str(n_rollouts)
    lines = [
        "",
        f"## {method}, {cell.env_id} {cell.kind}, {episodes} model episodes per policy",
        "",
        "| seed | policy | v1 | J_r | J_u | episode length / horizon | r_hat per step | u_hat per step |",
        "|---|---|---|---|---|---|---|---|",
    ]
    summary = [
        "",
        "| seed | spearman(v1, J_r) | spearman(v1, length) | spearman(v1, r_hat per step) | "
        "spearman(v1, u_hat per step) | median length / horizon |",
        "|---|---|---|---|---|---|",
    ]
    for seed in seeds:
        table = pool_rates(cell.offline_dir(seed, overrides), n_rollouts).sort_values("v1", kind="stable")
        for row in table.itertuples():
            lines.append(
                f"| {seed} | {row.policy} | {row.v1:.2f} | {row.J_r:.1f} | {row.J_u:.1f} | "
                f"{row.length:.1f} / {row.horizon} | {row.r_rate:.3f} | {row.u_rate:.3f} |"
            )
        # Every episode runs to the horizon on a task without termination: no rank correlation with the length.
        rank = {
            column: "n/a" if table[column].nunique() == 1 else f"{table.v1.corr(table[column], method='spearman'):.2f}"
            for column in ("J_r", "length", "r_rate", "u_rate")
        }
        summary.append(
            f"| {seed} | {rank['J_r']} | {rank['length']} | {rank['r_rate']} | {rank['u_rate']} | "
            f"{table.length.median():.1f} / {table.horizon.iloc[0]} |"
        )
    return lines + summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_cell_arguments(parser)
    parser.add_argument("--rollouts", type=int, help="model episodes per policy (default: the job's own number)")
    parser.add_argument("--ablation", choices=sorted(ABLATIONS), help="read this ablation's variants")
    parser.add_argument("--variant", nargs="+", default=[""], help="with --ablation: the variants to read")
    parser.add_argument("--append", action="store_true", help="add the tables after the --out file's text")
    args = parser.parse_args()
    root = os.path.basename(results_folder(args.results, args.preset, args.ablation))
    cell = parse_cell(args, root)
    lines = markdown_head(f"Reward and uncertainty per model step ({root})", __doc__)
    if args.append:
        lines = ["", lines[-1]]
    for variant in args.variant:
        overrides = () if args.ablation is None else tuple(ABLATIONS[args.ablation][variant].items())
        lines += rates_tables(cell, args.seeds, "hip3" if not variant else f"hip3[{variant}]", overrides, args.rollouts)
    write_table(lines, args.out, append=args.append)


if __name__ == "__main__":
    main()
