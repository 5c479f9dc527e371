"""
Where one MOSAIC reference vector goes on a cached model: why HalfCheetah's pool stays at its initial policy.

Trains one MOSAIC policy toward ``--vector`` on a fitted ensemble (a benchmark artifact) for ``--updates`` gradient
updates, one per model VecEnv step as in HiP3's offline jobs, then reports the share of ascent-stage updates, the
last logged normalized objectives, the policy's action statistics on dataset states and its real return. Rows:

- ``MOSAIC``: as HiP3 trains it;
- ``MOSAIC, J from 0, u above floor``: rewards shifted by ``-min(0, r_min)`` (so J_r_norm, like J_u_norm, starts at
  0 with the critics' initial value 0) and u measured above its 5% quantile on the dataset (so u_hat is about 1 on
  the model's own data); HiP3 makes neither change;
- the same with an initial alpha of 0.1;
- ``SB3 SAC on r_hat``: SB3's SAC on the same model env, the same updates, as the yardstick of what the budget buys.

    python benchmarks/bench_mosaic_vector.py --env HalfCheetah-v4 \\
        --dataset ../shared/datasets/halfcheetah-random.npz \\
        --ensemble benchmarks/results/mini/artifacts/halfcheetah-random/seed0/ensemble.pt \\
        --horizon 3 --updates 3600 --out benchmarks/results/mosaic_vector.md [--append]
"""

import argparse
import os
import shlex
import sys
import tempfile
from typing import Any

import numpy as np
import pandas as pd
import torch as th
from bench_critic_ascent import real_return, write_table
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from sb3_hip3.data import load_dataset
from sb3_hip3.dynamics import ModelEnvVecEnv, ProbabilisticEnsemble
from sb3_hip3.mosaic import MOSAIC

FLOOR_QUANTILE = 0.05


class UncertaintyAboveFloor(VecEnvWrapper):
    """Reports ``max(u - floor, 0)`` as the step infos' uncertainty: u measured from the model's noise on its data."""

    def __init__(self, venv: VecEnv, floor: float) -> None:
        super().__init__(venv)
        self.floor = floor

    def reset(self) -> Any:
        return self.venv.reset()

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        for info in infos:
            info["uncertainty"] = max(info["uncertainty"] - self.floor, 0.0)
        return obs, rewards, dones, infos


def action_statistics(model: SAC, states: np.ndarray) -> tuple[float, float]:
    """Mean |mean action| and mean std of the policy's Gaussian (before tanh) on ``states`` (n, obs_dim)."""
    with th.no_grad():
        mean, log_std, _ = model.policy.actor.get_action_dist_params(th.as_tensor(states))
    return float(mean.abs().mean()), float(log_std.exp().mean())


def train_row(args: argparse.Namespace, label: str, shift: bool, floor: bool, ent_coef: str) -> str:
    dataset = load_dataset(args.dataset, env_id=args.env)
    ensemble = ProbabilisticEnsemble.load(args.ensemble, device="cpu")
    r_min, r_max = float(dataset.rewards.min()), float(dataset.rewards.max())
    offset = -min(0.0, r_min) if shift else 0.0
    model_env: VecEnv = ModelEnvVecEnv(
        ensemble,
        dataset.observations,
        env_id=args.env,
        horizon=args.horizon,
        n_envs=args.n_envs,
        reward_fn=lambda obs, actions, next_obs, rewards, u: rewards + offset,
        seed=args.seed,
    )
    if floor:
        rows = np.random.default_rng(args.seed).choice(len(dataset.observations), 5000, replace=False)
        _, _, u_data = ensemble.predict(dataset.observations[rows], dataset.actions[rows], deterministic=True)
        model_env = UncertaintyAboveFloor(model_env, float(np.quantile(u_data, FLOOR_QUANTILE)))
    common = {"policy_kwargs": {"net_arch": args.net_arch}, "seed": args.seed, "device": "cpu"}
    model: SAC
    if label.startswith("SB3 SAC"):
        model = SAC("MlpPolicy", model_env, learning_starts=args.n_envs * 20, **common)
    else:
        model = MOSAIC(
            "MlpPolicy",
            model_env,
            reference_vector=tuple(args.vector),
            reward_bounds=(r_min + offset, r_max + offset),
            kappa=args.kappa,
            constraint_threshold=args.psi,
            max_ent_coef=1.0,
            ent_coef=ent_coef,
            **common,
        )
    with tempfile.TemporaryDirectory() as log_dir:
        model.set_logger(configure(log_dir, ["csv"]))
        model.learn(args.updates * args.n_envs, log_interval=1000)
        log = pd.read_csv(os.path.join(log_dir, "progress.csv"))
    mean_abs, std = action_statistics(model, dataset.observations[:2000].astype(np.float32))
    ret = real_return(model, args.env, args.episodes)
    if "train/stage" in log:
        logged = log.dropna(subset=["train/stage"])
        ascent = f"{logged['train/stage'].mean():.2f}"
        objectives = f"{logged['train/J_r'].iloc[-1]:.3f}, {logged['train/J_u'].iloc[-1]:.3f}"
    else:
        ascent, objectives = "n/a", "n/a"
    return f"| {label} | {ascent} | {objectives} | {mean_abs:.2f} | {std:.2f} | {ret:.0f} |"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="HalfCheetah-v4")
    parser.add_argument("--dataset", required=True, help="the .npz the ensemble was fitted to (start states, bounds)")
    parser.add_argument("--ensemble", required=True, help="a saved ProbabilisticEnsemble (ensemble.pt)")
    parser.add_argument("--horizon", type=int, default=3, help="model rollout length (Table 6: 3 for HalfCheetah)")
    parser.add_argument("--updates", type=int, default=3600, help="gradient updates (mini: 18 blocks x 200)")
    parser.add_argument("--vector", type=float, nargs=2, default=[0.5, 0.5])
    parser.add_argument("--kappa", type=float, default=1.5)
    parser.add_argument("--psi", type=float, default=0.985)
    parser.add_argument("--net-arch", type=int, nargs="+", default=[128, 128])
    parser.add_argument("--n-envs", type=int, default=50)
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out", default=None)
    parser.add_argument("--append", action="store_true", help="add this run's table to --out instead of replacing it")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    lines = [
        f"# One MOSAIC reference vector on a cached model ({args.env}, {os.path.basename(args.dataset)})",
        "",
        "Command: `python benchmarks/bench_mosaic_vector.py " + shlex.join(sys.argv[1:] if argv is None else argv) + "`",
        "",
        f"{args.updates:,} updates toward v = {tuple(args.vector)}; ascent share = the fraction of logged updates in the"
        " ascent stage; J = the last logged normalized (J_r, J_u); action statistics on 2,000 dataset states; real"
        f" return of {args.episodes} deterministic episodes (seeds 10000+).",
        "",
        "| run | ascent share | J (last) | mean abs. mean action | mean std | real return |",
        "|---|---|---|---|---|---|",
    ]
    rows = (
        ("MOSAIC", False, False, "auto"),
        ("MOSAIC, J from 0, u above floor", True, True, "auto"),
        ("MOSAIC, J from 0, u above floor, alpha 0.1", True, True, "auto_0.1"),
        ("SB3 SAC on r_hat", False, False, "auto"),
    )
    for label, shift, floor, ent_coef in rows:
        lines.append(train_row(args, label, shift, floor, ent_coef))
        print(lines[-1], flush=True)
    write_table(lines, args.out, args.append)
    return 0


if __name__ == "__main__":
    sys.exit(main())
