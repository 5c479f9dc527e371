"""
What HiP3's reference vectors steer: per reference vector of a benchmark's HiP3 pools, the normalized objectives
``(J_r, J_u)`` its own critics logged first and last in training and the last alignment Psi (MOSAIC's ``train/J_r``,
``train/J_u``, ``train/psi``), with the share of its updates in the ascent stage (``train/stage``; the others are
correction steps on the objective that lags behind v), and per seed the Spearman rank correlation of v1 with the
critics' J_r share ``J_r / (J_r + J_u)`` next to that of v1 with the model-rollout ``J_r`` of the pool table
(``pools.csv``, what issue #11's criterion reads) and with its J_r share; the rank correlation of the rollout ``J_r``
with ``J_u`` (a trade-off makes it negative; on a terminating task a policy that survives longer in the model earns
more of both); and how far a vector's own snapshots, ``block_steps`` updates apart, lie from each other in real
return against the whole pool's range.

Reads the offline artifacts a benchmark run left (no training); ``--ablation`` / ``--variant`` read an ablation's
variant (its results root ``<preset>-ablation-<name>``), each ``--variant`` a table of its own.

    python benchmarks/bench_steering.py --results benchmarks/results --preset mini --cell hopper-random --seeds 0 1 2 \\
        --out benchmarks/results/steering.md
"""

import argparse
import json
import os

import pandas as pd
from bench_critic_ascent import write_table
from pool_artifacts import Cell, add_cell_arguments, markdown_head, parse_cell

from sb3_hip3.benchmark import ABLATIONS, results_folder


def critic_objectives(offline_dir: str) -> pd.DataFrame:
    """
    One row per reference vector: v1, the first and last logged normalized J_r and J_u of its training, the last Psi,
    and the ascent stage's share of its updates (the log's rows are means over equal blocks of updates).
    """
    rows = []
    for name in sorted(os.listdir(offline_dir)):
        job_file = os.path.join(offline_dir, name, "job.json")
        if not os.path.exists(job_file):
            continue
        with open(job_file) as file:
            v1 = json.load(file)["reference_vector"][0]
        log = pd.read_csv(os.path.join(offline_dir, name, "logs", "progress.csv"))
        first, last = log.iloc[0], log.iloc[-1]
        rows.append(
            {
                "vector": name, "v1": v1, "J_r0": first["train/J_r"], "J_u0": first["train/J_u"], "J_r": last["train/J_r"],
                "J_u": last["train/J_u"], "psi": last["train/psi"], "ascent": log["train/stage"].mean(),
            }
        )  # fmt: skip
    return pd.DataFrame(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_cell_arguments(parser)
    parser.add_argument("--ablation", choices=sorted(ABLATIONS), help="read this ablation's variants")
    parser.add_argument("--variant", nargs="+", default=[""], help="with --ablation: the variants to read")
    args = parser.parse_args()
    root = os.path.basename(results_folder(args.results, args.preset, args.ablation))
    cell = parse_cell(args, root)
    pools = pd.read_csv(os.path.join(cell.layout.root, "pools.csv"))
    lines = markdown_head(f"What the reference vectors steer ({root}, {args.cell})", __doc__)
    for variant in args.variant:
        overrides = () if args.ablation is None else tuple(ABLATIONS[args.ablation][variant].items())
        method = "hip3" if not variant else f"hip3[{variant}]"
        lines += steering_tables(cell, pools, args.seeds, method, overrides)
    write_table(lines, args.out, append=False)


def steering_tables(
    cell: Cell, pools: pd.DataFrame, seeds: list[int], method: str, overrides: tuple[tuple[str, object], ...]
) -> list[str]:
    """The per-vector table and the per-seed summary of one method (``hip3`` or an ablation's ``hip3[variant]``)."""
    lines = [
        "",
        f"## {method}",
        "",
        "| seed | vector | v1 | critic J first | critic J_r | critic J_u | critic J_r share | last Psi | ascent share |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    summary = [
        "",
        "| seed | spearman(v1, critic J_r share) | spearman(v1, rollout J_r) | spearman(v1, rollout J_r share) | "
        "spearman(rollout J_r, J_u) | real return: median range within a vector / pool range |",
        "|---|---|---|---|---|---|",
    ]
    for seed in seeds:
        offline = os.path.join(cell.offline_dir(seed, overrides), "offline")
        table = critic_objectives(offline)
        table["share"] = table.J_r / (table.J_r + table.J_u)
        for row in table.itertuples():
            lines.append(
                f"| {seed} | {row.vector} | {row.v1:.2f} | ({row.J_r0:.2f}, {row.J_u0:.2f}) | {row.J_r:.2f} | {row.J_u:.2f} | "
                f"{row.share:.2f} | {row.psi:.3f} | {row.ascent:.2f} |"
            )
        in_cell = (pools.env == cell.env_id) & (pools.dataset == cell.kind)
        pool = pools[in_cell & (pools.method == method) & (pools.seed == seed)]
        rollout_share = pool.J_r / (pool.J_r + pool.J_u)
        # A snapshot is named <vector>-<phase>-<index> (sb3_hip3.hip3.offline).
        by_vector = pool.real_return.groupby(pool.policy.str.split("-").str[0])
        within = float((by_vector.max() - by_vector.min()).median())
        summary.append(
            f"| {seed} | {table.v1.corr(table.share, method='spearman'):.2f} | "
            f"{pool.v1.corr(pool.J_r, method='spearman'):.2f} | {pool.v1.corr(rollout_share, method='spearman'):.2f} | "
            f"{pool.J_r.corr(pool.J_u, method='spearman'):.2f} | "
            f"{within:.0f} / {pool.real_return.max() - pool.real_return.min():.0f} |"
        )
    return lines + summary


if __name__ == "__main__":
    main()
