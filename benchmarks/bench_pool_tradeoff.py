"""
Does the model hold a trade-off between optimism and pessimism for a pool to cover? From a benchmark's ``pools.csv``
(no training): per pool, whether its policies' model-rollout objectives J_r and J_u trade against each other, and
whether the reference vector (HiP3) or the penalty (the linear-scalarization pool, ``r_hat - lambda u``) steers them.

If less pessimism bought model reward, the LS pool's lambda = 0 policies would have the highest J_r and the lowest
J_u (Spearman(lambda, J_r) < 0 < Spearman(lambda, J_u)) and J_r, J_u would fall along a front (Spearman(J_r, J_u)
< 0). Where instead J_r and J_u rise together across every pool, the policies that stay where the model is sure are
also the ones it predicts the most reward for, and no objective weighting has a trade-off to steer along.

    python benchmarks/bench_pool_tradeoff.py --pools benchmarks/results/mini/pools.csv benchmarks/results/midi/pools.csv \\
        --out benchmarks/results/pool_tradeoff.md

Each file's preset (the LS pool's penalties) is its folder's: ``<preset>`` or ``<preset>-ablation-<name>``.
"""

import argparse
import os
import shlex
import sys

import numpy as np
import pandas as pd
from bench_critic_ascent import write_table

from sb3_hip3.hyperparameters import load_hyperparams


def job_index(policy: str) -> int:
    """The reference-vector job a pool entry came from: ``ref3-plus-0`` -> 3."""
    return int(policy.split("-", 1)[0].removeprefix("ref"))


def steering(pool: pd.DataFrame, penalties: list[float] | None) -> pd.DataFrame:
    """
    ``pool``'s rows with their steering value: the LS pool's lambda of each entry's job (``penalties``), HiP3's v1.
    """
    pool = pool.copy()
    if penalties is None:
        pool["steer"] = pool["v1"]
    else:
        pool["steer"] = [penalties[job_index(policy)] for policy in pool["policy"]]
    return pool


def penalties_of(env_id: str, preset: str) -> list[float]:
    """The LS pool's penalties lambda_i, one per job, at ``preset``."""
    return [float(penalty) for penalty in load_hyperparams("ls_pool", env_id, preset=preset)["penalties"]]


def pool_summary(pools: pd.DataFrame) -> pd.DataFrame:
    """One row per (preset, method, env, dataset, seed): the Spearman correlations and ranges this benchmark reports."""
    rows = []
    for (preset, method, env, dataset, seed), pool in pools.groupby(["preset", "method", "env", "dataset", "seed"]):
        penalties = penalties_of(str(env), str(preset)) if method == "ls_pool" else None
        pool = steering(pool, penalties)
        rows.append(
            {
                "preset": preset,
                "method": method,
                "env": env,
                "dataset": dataset,
                "seed": seed,
                "policies": len(pool),
                "steered by": "lambda" if penalties is not None else "v1",
                "spearman(steer, J_r)": pool["steer"].corr(pool["J_r"], method="spearman"),
                "spearman(steer, J_u)": pool["steer"].corr(pool["J_u"], method="spearman"),
                "spearman(J_r, J_u)": pool["J_r"].corr(pool["J_u"], method="spearman"),
                "J_r min": pool["J_r"].min(),
                "J_r max": pool["J_r"].max(),
                "J_u min": pool["J_u"].min(),
                "J_u max": pool["J_u"].max(),
                "real return min": pool["real_return"].min(),
                "real return max": pool["real_return"].max(),
            }
        )
    return pd.DataFrame(rows)


def by_penalty(pools: pd.DataFrame) -> pd.DataFrame:
    """The LS pools' mean objectives and real return per penalty lambda, over the snapshots of its job and the seeds."""
    tables = []
    for (preset, env, dataset), cell in pools[pools["method"] == "ls_pool"].groupby(["preset", "env", "dataset"]):
        cell = steering(cell, penalties_of(str(env), str(preset))).rename(columns={"steer": "lambda"})
        table = cell.groupby("lambda")[["J_r", "J_u", "real_return"]].mean().reset_index()
        table.insert(0, "dataset", dataset)
        table.insert(0, "env", env)
        table.insert(0, "preset", preset)
        table.insert(4, "snapshots", cell.groupby("lambda").size().to_numpy())
        tables.append(table)
    return pd.concat(tables, ignore_index=True) if tables else pd.DataFrame()


def cross_dominance(pools: pd.DataFrame) -> pd.DataFrame:
    """
    Where a HiP3 pool and an LS pool share a model (the same preset, cell and seed): the share of each one's policies
    that some policy of the other beats on both objectives (>= on both, > on one).
    """
    rows = []
    for (preset, env, dataset, seed), cell in pools.groupby(["preset", "env", "dataset", "seed"]):
        methods = {method: group[["J_r", "J_u"]].to_numpy() for method, group in cell.groupby("method")}
        if not {"hip3", "ls_pool"} <= set(methods):
            continue
        row = {"preset": preset, "env": env, "dataset": dataset, "seed": seed}
        for method, other in (("hip3", "ls_pool"), ("ls_pool", "hip3")):
            mine, theirs = methods[method], methods[other]
            beaten = [((theirs >= point).all(axis=1) & (theirs > point).any(axis=1)).any() for point in mine]
            row[f"{method} policies beaten by {other}"] = float(np.mean(beaten))
        rows.append(row)
    return pd.DataFrame(rows)


def markdown(table: pd.DataFrame) -> list[str]:
    """``table`` as a markdown table, floats to 2 decimals."""
    cells = table.map(lambda value: f"{value:.2f}" if isinstance(value, float) else str(value))
    return [
        "| " + " | ".join(table.columns) + " |",
        "|" + "---|" * len(table.columns),
        *("| " + " | ".join(row) + " |" for row in cells.itertuples(index=False)),
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pools", nargs="+", required=True, help="benchmark pools.csv files")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    tables = []
    for path in args.pools:
        table = pd.read_csv(path)
        table.insert(0, "preset", os.path.basename(os.path.dirname(os.path.abspath(path))).split("-ablation-")[0])
        tables.append(table)
    pools = pd.concat(tables, ignore_index=True)
    command = shlex.join(["python", os.path.relpath(sys.argv[0]), *(argv if argv is not None else sys.argv[1:])])
    lines = [
        "# Is there a trade-off between J_r and J_u for a pool to cover?",
        "",
        f"Command: `{command}`",
        "",
        "Per pool: Spearman correlations of the steering value (HiP3: v1, the weight on optimism; LS pool: lambda, the "
        "penalty on uncertainty) with the model-rollout objectives, and of J_r with J_u.",
        "",
        *markdown(pool_summary(pools)),
    ]
    penalties = by_penalty(pools)
    if not penalties.empty:
        lines += ["", "The LS pools per penalty (mean over each job's snapshots and the seeds):", "", *markdown(penalties)]
    dominance = cross_dominance(pools)
    if not dominance.empty:
        lines += ["", "HiP3 against the LS pool on the same model (share of each pool's policies the other beats):", ""]
        lines += markdown(dominance)
    write_table(lines, args.out, append=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
