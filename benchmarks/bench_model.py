"""
Throughput of the world model: ensemble training (transitions/s) and ``ModelEnvVecEnv.step`` at 50 and 50,000
sub-envs, next to a real MuJoCo env stepped by SB3's ``DummyVecEnv`` in the same run.

    python benchmarks/bench_model.py --env Hopper-v4 --threads 1 2 --out benchmarks/results/model.md

The ensemble is the paper's (7 members, 5 elites, 4x200 swish, batch 256); the data are random transitions of
the env's shapes, since throughput does not depend on what is learned.
"""

import argparse
import os
import platform
import sys
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.env_util import make_vec_env

import sb3_hip3  # noqa: F401  (registers the novel envs)
from sb3_hip3.common.io import write_text_atomically
from sb3_hip3.dynamics.ensemble import ProbabilisticEnsemble
from sb3_hip3.dynamics.model_env import ModelEnvVecEnv


def random_dataset(env: gym.Env, n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs_dim, action_dim = env.observation_space.shape[0], env.action_space.shape[0]
    obs = rng.normal(size=(n, obs_dim)).astype(np.float32)
    return {
        "observations": obs,
        "actions": rng.uniform(-1, 1, size=(n, action_dim)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "next_observations": (obs + 0.1 * rng.normal(size=obs.shape)).astype(np.float32),
    }


def time_fit(ensemble: ProbabilisticEnsemble, data: dict[str, np.ndarray], epochs: int) -> float:
    """Training transitions per second: each transition of the training split, once per epoch, all members."""
    start = time.perf_counter()
    metrics = ensemble.fit(data, max_epochs=epochs)
    elapsed = time.perf_counter() - start
    return metrics["n_train"] * metrics["epochs"] / elapsed


def time_steps(venv, n_envs: int, min_seconds: float) -> float:
    """Sub-env steps per second of ``venv.step`` with uniformly random actions."""
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(n_envs, *venv.action_space.shape)).astype(np.float32)
    venv.reset()
    venv.step(actions)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < min_seconds:
        venv.step(actions)
        steps += 1
    return steps * n_envs / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v4")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--train-size", type=int, default=20_000)
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--min-seconds", type=float, default=3.0)
    parser.add_argument("--out", default=None, help="markdown file to write (atomically)")
    args = parser.parse_args()

    env = gym.make(args.env)
    data = random_dataset(env, args.train_size, seed=0)
    rows = []
    for threads in args.threads:
        th.set_num_threads(threads)
        ensemble = ProbabilisticEnsemble(env.observation_space, env.action_space, seed=0, device="cpu")
        fit_rate = time_fit(ensemble, data, args.epochs)
        model_rates = {}
        for n_envs in (50, 50_000):
            venv = ModelEnvVecEnv(ensemble, data["observations"], env_id=args.env, horizon=5, n_envs=n_envs, seed=0)
            model_rates[n_envs] = time_steps(venv, n_envs, args.min_seconds)
        real_venv = make_vec_env(args.env, n_envs=50, seed=0)
        real_rate = time_steps(real_venv, 50, args.min_seconds)
        real_venv.close()
        rows.append((threads, fit_rate, model_rates[50], model_rates[50_000], real_rate))
        print(
            f"threads={threads}: fit {fit_rate:,.0f} transitions/s, model step {model_rates[50]:,.0f} / "
            f"{model_rates[50_000]:,.0f} sub-env steps/s at 50 / 50,000 envs, real {args.env} x50 {real_rate:,.0f} steps/s"
        )

    lines = [
        f"# World-model throughput ({args.env})",
        "",
        "Command: `python " + " ".join(["benchmarks/bench_model.py", *sys.argv[1:]]) + "`",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {th.__version__}, CPU.",
        f"Ensemble: 7 members (5 elites), 4x200 swish, batch 256; fit on {args.train_size:,} random transitions "
        f"(80 % train split) for {args.epochs} epochs. Model steps use `ModelEnvVecEnv` with the {args.env} termination "
        f"function and random actions; the real env is SB3's `DummyVecEnv` of 50 `{args.env}` in the same run.",
        "",
        "| torch threads | ensemble fit (transitions/s) | model step, 50 envs (steps/s) | model step, 50,000 envs (steps/s) "
        f"| real {args.env}, 50 envs (steps/s) | 50,000-env model step / real step |",
        "|---|---|---|---|---|---|",
    ]
    for threads, fit_rate, rate_50, rate_50k, real_rate in rows:
        ratio = rate_50k / real_rate
        lines.append(f"| {threads} | {fit_rate:,.0f} | {rate_50:,.0f} | {rate_50k:,.0f} | {real_rate:,.0f} | {ratio:.1f}x |")
    lines += [
        "",
        "A fit transition is one training-split transition seen by all 7 members in one epoch. One call of "
        "`step` at 50,000 envs is one MBPO rollout step of the online stage (Table 6b rollout batch size).",
        "",
    ]
    if args.out:
        write_text_atomically(args.out, "\n".join(lines))


if __name__ == "__main__":
    main()
