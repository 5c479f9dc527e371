"""
Is a faster offline temperature safe, and what does it change in a pool? HiP3's offline stage at a preset with
``offline_ent_coef_learning_rate`` set to ``--rate``, next to the benchmark's own pools of the same cell and seeds
(the preset as it is, the benchmark's artifacts), both measured the same way.

Adam moves log alpha by at most about its learning rate per update, so mini's 4,000 updates per reference vector at
3e-4 stop alpha at exp(-1.2) = 0.30 at the most (every mini vector's ends there). Per pool: each vector's last alpha,
the policies' real same-task returns (5 seeded deterministic episodes each, the benchmark's ``pools.csv`` seeds),
their J_r and J_u over 1,000 model steps (50 model episodes, ``bench_pool_horizon``), Spearman(v1, J_r over 1,000
steps) and the mean absolute action on 2,048 dataset states.

    python benchmarks/bench_offline_alpha.py --results benchmarks/results --data-dir ../shared/datasets \\
        --preset mini --cell hopper-random --seeds 0 1 2 --rate 0.015 --work /tmp/offline-alpha \\
        --out benchmarks/results/offline_alpha.md
"""

import argparse
import os
import shlex
import shutil
import sys

import numpy as np
import pandas as pd
import torch as th
from bench_action_gradient import ascent_weight_rows
from bench_critic_ascent import write_table
from bench_pool_horizon import pool_objectives
from bench_topk import hip3_pool_path

from sb3_hip3.benchmark import FAMILY_ENV_IDS, Layout
from sb3_hip3.benchmark.settings import preset_settings
from sb3_hip3.common.evaluation import evaluation_seed
from sb3_hip3.data import load_dataset
from sb3_hip3.hip3.diagnostics import pool_table
from sb3_hip3.hip3.pool import ParetoPool
from sb3_hip3.mosaic import MOSAIC
from sb3_hip3.recipes import make_pool_builder


def train_pool(env_id: str, preset: str, dataset_path: str, ensemble_path: str, run_dir: str, seed: int, rate: float) -> str:
    """HiP3's offline stage with the preset's settings and the temperature rate ``rate`` (resumes); its pool.zip."""
    os.makedirs(os.path.join(run_dir, "model"), exist_ok=True)
    if not os.path.exists(os.path.join(run_dir, "model", "ensemble.pt")):
        shutil.copyfile(ensemble_path, os.path.join(run_dir, "model", "ensemble.pt"))
    settings = preset_settings(env_id, preset, [("offline_ent_coef_learning_rate", rate)])
    settings.pop("n_timesteps")
    hip3 = make_pool_builder("hip3", env_id, settings, run_dir=run_dir, n_jobs=1, seed=seed, device="cpu", verbose=0)
    hip3.learn_offline(load_dataset(dataset_path, env_id=env_id))
    return os.path.join(run_dir, "pool.zip")


def pool_rows(pool_path: str, env_id: str, seed: int, observations: th.Tensor) -> pd.DataFrame:
    """Per policy: v1, last alpha of its vector, real return, J over 1,000 model steps, mean |action|."""
    pool = ParetoPool.load(pool_path)
    real = pd.DataFrame(pool_table(pool, env_id, n_episodes=5, seed=evaluation_seed(seed)))[["policy", "real_return"]]
    model_j = pool_objectives(pool_path, env_id, [1000], 50, seed + 1)
    model_j = model_j[model_j["horizon"] == "1000"][["policy", "v1", "J_r", "J_u"]]
    rows = model_j.merge(real, on="policy")
    alphas = {row["reference"]: row["alpha_last"] for row in ascent_weight_rows(os.path.dirname(pool_path))}
    actions = {}
    for entry in pool:
        model = entry.load_model("cpu", MOSAIC)
        with th.no_grad():
            actions[entry.name] = float(model.actor(observations, deterministic=True).abs().mean())
    rows["alpha_last"] = [alphas[policy.split("-")[0]] for policy in rows["policy"]]
    rows["mean_abs_action"] = rows["policy"].map(actions)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", required=True, help="the benchmark results folder that holds <preset>/")
    parser.add_argument("--data-dir", required=True, help="the benchmark's --data-dir (ready datasets)")
    parser.add_argument("--preset", default="mini")
    parser.add_argument("--cell", default="hopper-random")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--rate", type=float, default=0.015, help="offline_ent_coef_learning_rate of the new pools")
    parser.add_argument("--work", required=True, help="folder of the new pools' runs (resumed when there)")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    th.set_num_threads(1)
    family, kind = args.cell.split("-", 1)
    env_id = FAMILY_ENV_IDS[family]
    dataset_path = os.path.join(args.data_dir, f"{args.cell}.npz")
    dataset = load_dataset(dataset_path, env_id=env_id)
    index = np.random.default_rng(0).choice(len(dataset.observations), size=2048, replace=False)
    observations = th.as_tensor(dataset.observations[index], dtype=th.float32)
    layout = Layout(os.path.join(args.results, args.preset), None, args.preset)
    tables = []
    for seed in args.seeds:
        pools = {
            "preset": hip3_pool_path(args.results, args.preset, args.cell, seed),
            f"rate {args.rate:g}": train_pool(
                env_id, args.preset, dataset_path, layout.ensemble_path(env_id, kind, seed),
                os.path.join(args.work, f"{args.cell}-seed{seed}"), seed, args.rate,
            ),
        }  # fmt: skip
        for label, path in pools.items():
            tables.append(pool_rows(path, env_id, seed, observations).assign(seed=seed, alpha_rate=label))
            print(tables[-1].round(2).to_string(), flush=True)
    table = pd.concat(tables)
    lines = [
        f"# A faster offline temperature ({args.preset}, {args.cell}, seeds {args.seeds})",
        "",
        "Command: `" + shlex.join(["python", *sys.argv]) + "`",
        "",
        *__doc__.strip().splitlines()[:-4],
        "",
        "Per pool (`preset`: the benchmark's pool at the preset's settings; `rate`: the same with "
        "`offline_ent_coef_learning_rate`):",
        "",
        "| seed | temperature | alpha last (min-max) | real return mean | real return max | real return, v1 > 0.5 "
        "| J_r 1000 mean | spearman(v1, J_r 1000) | mean abs action |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for (seed, label), pool in table.groupby(["seed", "alpha_rate"], sort=False):
        optimistic = pool[pool["v1"] > 0.5]
        lines.append(
            f"| {seed} | {label} | {pool['alpha_last'].min():.2g}-{pool['alpha_last'].max():.2g} "
            f"| {pool['real_return'].mean():.0f} | {pool['real_return'].max():.0f} | {optimistic['real_return'].mean():.0f} "
            f"| {pool['J_r'].mean():.0f} | {pool['v1'].corr(pool['J_r'], method='spearman'):.2f} "
            f"| {pool['mean_abs_action'].mean():.2f} |"
        )
    write_table(lines, args.out, append=False)
    if args.out is not None:
        table.to_csv(os.path.splitext(args.out)[0] + ".csv", index=False)


if __name__ == "__main__":
    main()
