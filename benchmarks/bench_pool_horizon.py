"""
Does J_r rise with v1 once the model rollouts that measure it are long enough? From a benchmark's saved HiP3 pools
(no training): every pool policy's ``(J_r, J_u)`` by rollouts in its job's own model, as HiP3 measures them at the
switch (``model_eval_horizon`` steps, undiscounted, deterministic actions), again at longer horizons, and as the
discounted return its critics estimate (gamma = the policy's, rolled out to the longest horizon).

On the ``mini`` Hopper pools ``pools.csv`` has J_r within 20-53 over 50 steps for policies whose real returns span
50-1,000: a 50-step sum counts Hopper's alive bonus and little of how long or how fast a policy goes. If J_r over a
longer horizon rises with v1 where the 50-step one does not, the reference vectors steer and the pool's
Spearman(v1, J_r) is a property of the measuring horizon. Per pool and horizon: Spearman of v1 with J_r and J_u, and
of J_r with the real same-task return (``pools.csv``, 5 episodes).

    python benchmarks/bench_pool_horizon.py --results benchmarks/results --preset mini --cells hopper-random \\
        --seeds 0 1 2 --horizons 50 200 1000 --out benchmarks/results/pool_horizon.md
"""

import argparse
import os
import shlex
import sys

import numpy as np
import pandas as pd
import torch as th
from bench_critic_ascent import write_table
from bench_topk import hip3_pool_path

from sb3_hip3.benchmark import FAMILY_ENV_IDS
from sb3_hip3.common.io import atomic_path
from sb3_hip3.dynamics.ensemble import ProbabilisticEnsemble
from sb3_hip3.dynamics.model_env import ModelEnvVecEnv
from sb3_hip3.dynamics.rollouts import model_rollout_objectives
from sb3_hip3.hip3.pool import ParetoPool
from sb3_hip3.mosaic import MOSAIC


def pool_objectives(pool_path: str, env_id: str, horizons: list[int], n_rollouts: int, seed: int) -> pd.DataFrame:
    """
    One row per (policy, horizon): ``J_r``, ``J_u`` (undiscounted sums over ``horizon`` model steps), and per policy
    one more row, horizon ``"discounted"``: the gamma-discounted sums over ``max(horizons)`` steps.

    Every policy and horizon starts from the same ``n_rollouts`` start states (the model env is seeded alike).
    """
    job_dir = os.path.dirname(pool_path)
    ensemble = ProbabilisticEnsemble.load(os.path.join(job_dir, "model", "ensemble.pt"), device="cpu")
    start_states = np.load(os.path.join(job_dir, "model", "start_states.npy"))
    rows = []
    for entry in ParetoPool.load(pool_path):
        model = entry.load_model("cpu", MOSAIC)
        assert isinstance(model, MOSAIC)
        measures = [(str(h), h, 1.0) for h in horizons] + [("discounted", max(horizons), float(model.gamma))]
        for label, horizon, gamma in measures:
            env = ModelEnvVecEnv(ensemble, start_states, env_id=env_id, horizon=horizon, n_envs=n_rollouts, seed=seed)
            j_r, j_u = model_rollout_objectives(model, env, kappa=model.kappa, gamma=gamma)
            rows.append({"policy": entry.name, "v1": float(entry.reference_vector[0]), "horizon": label,
                         "J_r": float(j_r), "J_u": float(j_u)})  # fmt: skip
    return pd.DataFrame(rows)


def spearman(a: pd.Series, b: pd.Series) -> float:
    return float(a.corr(b, method="spearman"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", required=True, help="the benchmark results folder that holds <preset>/")
    parser.add_argument("--preset", default="mini")
    parser.add_argument("--cells", nargs="+", default=["hopper-random"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--horizons", type=int, nargs="+", default=[50, 200, 1000])
    parser.add_argument("--rollouts", type=int, default=20, help="model episodes per policy and horizon")
    parser.add_argument("--out", default=None)
    parser.add_argument("--append", action="store_true")
    args = parser.parse_args()
    th.set_num_threads(1)
    real = pd.read_csv(os.path.join(args.results, args.preset, "pools.csv"))
    real = real[real["method"] == "hip3"]
    rows, policies = [], []
    for cell in args.cells:
        family, dataset = cell.split("-", 1)
        env_id = FAMILY_ENV_IDS[family]
        for seed in args.seeds:
            table = pool_objectives(
                hip3_pool_path(args.results, args.preset, cell, seed), env_id, args.horizons, args.rollouts, seed + 1
            )
            returns = real[(real["env"] == env_id) & (real["dataset"] == dataset) & (real["seed"] == seed)]
            table = table.merge(returns[["policy", "real_return"]], on="policy", how="left")
            if table["real_return"].isna().any():
                raise ValueError(f"{cell} seed {seed}: pools.csv lacks some of the pool's policies (regenerate it)")
            policies.append(table.assign(env=env_id, dataset=dataset, seed=seed))
            for horizon, group in table.groupby("horizon", sort=False):
                rows.append({
                    "env": env_id, "dataset": dataset, "seed": seed, "horizon": horizon,
                    "spearman(v1, J_r)": spearman(group["v1"], group["J_r"]),
                    "spearman(v1, J_u)": spearman(group["v1"], group["J_u"]),
                    "spearman(J_r, real return)": spearman(group["J_r"], group["real_return"]),
                    "J_r min": group["J_r"].min(), "J_r max": group["J_r"].max(),
                })  # fmt: skip
                print(rows[-1], flush=True)
    summary = pd.DataFrame(rows)
    lines = [
        f"# J_r of the pool policies by model-rollout horizon ({args.preset}, {' '.join(args.cells)}, seeds {args.seeds})",
        "",
        "Command: `" + shlex.join(["python", *sys.argv]) + "`",
        "",
        f"{args.rollouts} model episodes per policy and horizon from the same start states, deterministic actions, each"
        " pool's own model; `discounted`: gamma-discounted sums to the longest horizon (what the critics estimate). Real"
        " return: `pools.csv` (5 same-task episodes).",
        "",
        "| env | dataset | seed | horizon | spearman(v1, J_r) | spearman(v1, J_u) | spearman(J_r, real return) "
        "| J_r min | J_r max |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in summary.itertuples(index=False):
        lines.append(
            f"| {row[0]} | {row[1]} | {row[2]} | {row[3]} | {row[4]:.2f} | {row[5]:.2f} | {row[6]:.2f} | {row[7]:.1f} "
            f"| {row[8]:.1f} |"
        )
    means = summary.groupby(["env", "dataset", "horizon"], sort=False).mean(numeric_only=True)
    lines += ["", "Means over the seeds:", "", "| env | dataset | horizon | spearman(v1, J_r) | spearman(v1, J_u) "
              "| spearman(J_r, real return) |", "|---|---|---|---|---|---|"]  # fmt: skip
    for (env_id, dataset, horizon), row in means.iterrows():
        lines.append(
            f"| {env_id} | {dataset} | {horizon} | {row['spearman(v1, J_r)']:.2f} | {row['spearman(v1, J_u)']:.2f} "
            f"| {row['spearman(J_r, real return)']:.2f} |"
        )
    write_table(lines, args.out, args.append)
    if args.out is not None:
        csv_path = os.path.splitext(args.out)[0] + ".csv"
        table = pd.concat(policies)
        if args.append and os.path.exists(csv_path):
            table = pd.concat([pd.read_csv(csv_path), table])
        with atomic_path(csv_path) as tmp:
            table.to_csv(tmp, index=False)


if __name__ == "__main__":
    main()
