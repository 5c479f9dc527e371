"""
How well HiP3's top-K selection (Alg. 1 line 15, ``topk_method="online"``) ranks a pool by real rollouts cut at
``topk_horizon`` steps, against the policies' whole-episode returns, and what each horizon costs in real steps.

The benchmark's pools (Hopper random, mini) hold policies that move forward for tens of steps and then fall next to
policies that stand still for hundreds: a short horizon can rank them the wrong way round. For every pool policy this
runs ``--episodes`` seeded deterministic episodes on the task; the first one plays the selection's rollout (one
rollout, as ``topk_rollouts=1``), cut at each horizon h, and the mean whole return of the others is the policy's
worth. Per pool and horizon: the Spearman correlation of the h-step score with the worth, the worth of the chosen top
1 and mean worth of the chosen top K over the best possible, and the real steps the selection spends (every policy's
rollout to h or to its fall).

With ``--finalists F --finalist-episodes R`` each horizon also gets a two-stage rule: the F best by the h-step score
play R more whole episodes each (the episodes after the selection's rollout) and are ranked first, by those episodes'
mean return; the worth is then the mean of the episodes after those R. A single cut rollout misranks the top of a
strong pool (midi: a policy that earned most in 467 steps and fell, over ones that stood), whatever h is.

    python benchmarks/bench_topk.py --results <benchmark results root> --cell hopper-random --seeds 0 1 2 \\
        --horizons 100 200 300 500 1000 --out benchmarks/results/topk
"""

import argparse
import glob
import os
import shlex
import sys

import gymnasium as gym
import numpy as np
import pandas as pd
import torch as th
from bench_critic_ascent import write_table

from sb3_hip3.benchmark import FAMILY_ENV_IDS, Layout
from sb3_hip3.common.evaluation import evaluation_seed
from sb3_hip3.common.io import atomic_path
from sb3_hip3.common.scores import normalized_score
from sb3_hip3.envs import novel_env_id
from sb3_hip3.hip3.pool import ParetoPool
from sb3_hip3.mosaic import MOSAIC


def hip3_pool_path(results: str, preset: str, cell: str, seed: int) -> str:
    """The ``pool.zip`` of a benchmark's HiP3 offline job for ``cell`` (``<family>-<kind>``) and ``seed``."""
    family, kind = cell.split("-", 1)
    artifacts = Layout(os.path.join(results, preset), None, preset).artifacts(FAMILY_ENV_IDS[family], kind, seed)
    paths = sorted(glob.glob(os.path.join(artifacts, "hip3-*", "pool.zip")))
    if not paths:
        raise FileNotFoundError(f"No HiP3 pool under {artifacts}: run the benchmark's offline job first")
    return paths[0]


def episode_rewards(model: MOSAIC, env: gym.Env, seed: int) -> np.ndarray:
    """The per-step rewards, shape (episode length,), of one seeded deterministic episode."""
    obs, _ = env.reset(seed=seed)
    rewards, done = [], False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, _ = env.step(action)
        rewards.append(float(reward))
        done = terminated or truncated
    return np.asarray(rewards)


def pool_episodes(pool_path: str, env_id: str, n_episodes: int, seed: int, held_out: int = 0) -> list[dict]:
    """
    Every pool policy's episodes: name, the first episode's rewards (the selection's rollout), the next ``held_out``
    episodes' rewards (a second selection stage's) and the mean return of the episodes after those (the worth).
    """
    pool = ParetoPool.load(pool_path)
    env = gym.make(env_id)
    rows = []
    for entry in pool:
        model = entry.load_model("cpu", MOSAIC)
        episodes = [episode_rewards(model, env, seed + k) for k in range(n_episodes)]
        worth = float(np.mean([e.sum() for e in episodes[1 + held_out :]]))
        rows.append({"policy": entry.name, "rollout": episodes[0], "more": episodes[1 : 1 + held_out], "worth": worth})
    env.close()
    return rows


def rank_by_horizon(policies: list[dict], horizons: list[int], k: int, env_id: str, finalists: int = 0) -> list[dict]:
    """
    Per horizon (and with ``finalists`` > 0, per horizon and two-stage rule): rank correlation of the first stage's
    score with the worth, the chosen top-1 / top-K worth, and the steps spent.
    """
    worth = np.asarray([p["worth"] for p in policies])
    best = np.sort(worth)[::-1]
    rows = []
    for horizon, n_finalists in [(h, f) for h in horizons for f in sorted({0, finalists})]:
        scores = np.asarray([p["rollout"][:horizon].sum() for p in policies])
        order = np.argsort(-scores, kind="stable")
        steps = int(sum(min(len(p["rollout"]), horizon) for p in policies))
        if n_finalists:
            chosen = order[:n_finalists]
            second = np.asarray([np.mean([e.sum() for e in policies[i]["more"]]) for i in chosen])
            order = np.concatenate([chosen[np.argsort(-second, kind="stable")], order[n_finalists:]])
            steps += int(sum(len(e) for i in chosen for e in policies[i]["more"]))
        rows.append({
            "horizon": horizon,
            "finalists": n_finalists,
            "spearman": float(pd.Series(scores).corr(pd.Series(worth), method="spearman")),
            "top1_worth": float(worth[order[0]]),
            "top1_score": float(normalized_score(env_id, worth[order[0]])),
            "topk_worth": float(worth[order[:k]].mean()),
            "best_top1_worth": float(best[0]),
            "best_topk_worth": float(best[:k].mean()),
            "steps": steps,
        })  # fmt: skip
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", required=True, help="a benchmark results root holding the cell's pools")
    parser.add_argument("--preset", default="mini")
    parser.add_argument("--cell", default="hopper-random")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--tasks", nargs="+", default=["same", "novel"])
    parser.add_argument("--horizons", type=int, nargs="+", default=[100, 200, 300, 500, 1000])
    parser.add_argument("--k", type=int, default=3, help="K_on (mini and midi: 3)")
    parser.add_argument("--episodes", type=int, default=6, help="the selection's rollout + the episodes of the worth")
    parser.add_argument("--finalists", type=int, default=0, help="F: a second stage for the F best at each horizon")
    parser.add_argument("--finalist-episodes", type=int, default=0, help="R: whole episodes per finalist")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    if (args.finalists > 0) != (args.finalist_episodes > 0) or args.episodes <= 1 + args.finalist_episodes:
        parser.error("--finalists and --finalist-episodes go together, and --episodes must leave episodes for the worth")
    th.set_num_threads(1)
    family = args.cell.split("-", 1)[0]
    env_id = FAMILY_ENV_IDS[family]
    rows = []
    for seed in args.seeds:
        pool_path = hip3_pool_path(args.results, args.preset, args.cell, seed)
        for task in args.tasks:
            task_env = env_id if task == "same" else novel_env_id(env_id)
            policies = pool_episodes(pool_path, task_env, args.episodes, evaluation_seed(seed) or 0, args.finalist_episodes)
            for row in rank_by_horizon(policies, args.horizons, args.k, env_id, args.finalists):
                rows.append({"seed": seed, "task": task, **row})
                print(rows[-1], flush=True)
    table = pd.DataFrame(rows)
    if args.out is None:
        return
    os.makedirs(args.out, exist_ok=True)
    with atomic_path(os.path.join(args.out, f"{args.cell}.csv")) as tmp:
        table.to_csv(tmp, index=False)
    summary = table.groupby(["task", "horizon", "finalists"]).mean(numeric_only=True).drop(columns="seed")
    lines = [
        f"# Top-K selection by real rollouts cut at h steps ({args.preset}, {args.cell}, seeds {args.seeds}, K = {args.k})",
        "",
        *__doc__.strip().splitlines()[:-3],
        f"`{shlex.join(['python', *sys.argv])}`",
        "",
        "Means over the seeds (worth: mean whole-episode return of the policy; top-1 score: its normalized score):",
        "",
        "| task | h | finalists | spearman(h-step score, worth) | top-1 worth | top-1 score | best top-1 worth "
        "| top-K worth | best top-K worth | steps spent |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (task, horizon, n_finalists), row in summary.iterrows():
        lines.append(
            f"| {task} | {horizon} | {n_finalists} | {row.spearman:.2f} | {row.top1_worth:.0f} | {row.top1_score:.1f} | "
            f"{row.best_top1_worth:.0f} | {row.topk_worth:.0f} | {row.best_topk_worth:.0f} | {row.steps:.0f} |"
        )
    write_table(lines, os.path.join(args.out, f"{args.cell}.md"), append=False)


if __name__ == "__main__":
    main()
