"""
Train HiP3, MOSAIC or SAC from the command line, rl-zoo style.

    python -m sb3_hip3.train --algo hip3 --env Hopper-v4 --dataset random --online-env HopperNovel-v4 --preset smoke

Each run gets its own folder ``<log-folder>/<algo>/<env>_<n>/`` holding ``config.yml`` (the hyper-parameters used),
the models (``pool.zip``, ``hip3.zip`` and ``policies/*.zip`` for HiP3; ``<algo>.zip`` otherwise), ``evaluations.csv``
(``online_steps, return, normalized_score``), SB3 logs and PNGs (the pool's Pareto front, the learning curve, the
bandit's selection heat map).
"""

import argparse
import os
import sys
import tempfile
import time
from typing import Any

import gymnasium as gym
import numpy as np
import pandas as pd
import torch as th
import yaml
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor

import sb3_hip3  # noqa: F401  (registers the novel envs)
from sb3_hip3.common.evaluation import EVALUATION_COLUMNS, EvaluationCallback
from sb3_hip3.common.families import env_family
from sb3_hip3.common.hyperparams import PRESETS, load_hyperparams
from sb3_hip3.data import DATASET_KINDS, OfflineDataset, load_dataset, make_dataset
from sb3_hip3.dynamics import ModelEnvVecEnv, ProbabilisticEnsemble
from sb3_hip3.hip3 import HiP3
from sb3_hip3.mosaic import MOSAIC

ALGOS = ("hip3", "mosaic", "sac")

#: Transitions of a dataset generated on the fly, per preset (medium-replay keeps its whole replay buffer).
DATASET_SIZES = {"smoke": 2_000, "mini": 100_000, "paper": 1_000_000}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m sb3_hip3.train", description=__doc__.split("\n\n")[0])
    parser.add_argument("--algo", choices=ALGOS, default="hip3")
    parser.add_argument("--env", required=True, help="gymnasium id of the offline task, e.g. Hopper-v4")
    parser.add_argument(
        "--dataset",
        default="random",
        help=f"one of {', '.join(DATASET_KINDS)} (looked up in --data-dir, generated if missing) or a dataset file",
    )
    parser.add_argument("--online-env", default=None, help="gymnasium id of the online task (default: --env)")
    parser.add_argument("--preset", choices=PRESETS, default="paper")
    parser.add_argument("-conf", "--conf-file", default=None, help="YAML file overriding hyperparams/<algo>.yml")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("-f", "--log-folder", default="logs", help="root folder of the run folders")
    parser.add_argument("-n", "--n-timesteps", type=int, default=None, help="online budget (overrides the YAML)")
    parser.add_argument("--data-dir", default="data", help="where <family>-<kind>.npz datasets are found / generated")
    parser.add_argument("--n-jobs", type=int, default=None, help="processes for HiP3's reference vectors")
    parser.add_argument("--device", default="auto")
    parser.add_argument("-v", "--verbose", type=int, default=1)
    args = parser.parse_args(argv)
    for env_id in filter(None, (args.env, args.online_env)):
        if env_id not in gym.registry:
            parser.error(f"unknown env id {env_id!r}")
    return args


def run_folder(log_folder: str, algo: str, env_id: str) -> str:
    """``<log_folder>/<algo>/<env_id>_<n>`` with n one more than the largest existing one, as rl-zoo numbers runs."""
    root = os.path.join(log_folder, algo)
    os.makedirs(root, exist_ok=True)
    prefix = f"{env_id}_"
    numbers = [
        int(name[len(prefix) :]) for name in os.listdir(root) if name.startswith(prefix) and name[len(prefix) :].isdigit()
    ]
    path = os.path.join(root, f"{prefix}{max(numbers, default=0) + 1}")
    os.makedirs(path)
    return path


def resolve_dataset(spec: str, env_id: str, preset: str, data_dir: str, seed: int, verbose: int) -> OfflineDataset:
    """A dataset file, or a D4RL kind looked up as ``<data_dir>/<family>-<kind>.npz`` and generated when missing."""
    if spec not in DATASET_KINDS:
        return load_dataset(spec, env_id=env_id)
    path = os.path.join(data_dir, f"{env_family(env_id)}-{spec}.npz")
    if os.path.exists(path):
        return load_dataset(path, env_id=env_id)
    if verbose:
        print(f"Generating the {spec} dataset of {env_id} into {path}")
    size = None if spec == "medium-replay" else DATASET_SIZES[preset]
    dataset = make_dataset(env_id, spec, size, seed=seed, cache_dir=os.path.join(data_dir, "cache"), progress_bar=verbose > 0)
    dataset.save(path)
    return dataset


def write_atomically(path: str, text: str) -> None:
    fd, tmp_path = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".tmp")
    with os.fdopen(fd, "w") as file:
        file.write(text)
    os.replace(tmp_path, path)


def write_evaluations(folder: str, env_id: str, records: list[dict[str, Any]]) -> pd.DataFrame:
    frame = pd.DataFrame(records, columns=list(EVALUATION_COLUMNS))
    write_atomically(os.path.join(folder, "evaluations.csv"), frame.to_csv(index=False))
    return frame


def train_hip3(args: argparse.Namespace, hyperparams: dict[str, Any], folder: str, dataset: OfflineDataset) -> list[dict]:
    from sb3_hip3.plots import plot_bandit_heatmap, plot_learning_curves, plot_pareto_front

    n_timesteps = hyperparams.pop("n_timesteps")
    hyperparams.pop("policy", None)
    hip3 = HiP3(
        args.env,
        run_dir=folder,
        n_jobs=args.n_jobs,
        log_formats=("csv", "tensorboard"),
        seed=args.seed,
        device=args.device,
        verbose=args.verbose,
        **hyperparams,
    )
    start = time.perf_counter()
    hip3.learn_offline(dataset, progress_bar=args.verbose > 0)
    assert hip3.pool is not None
    plot_pareto_front(
        hip3.pool.objectives,
        os.path.join(folder, "pareto_front.png"),
        reference_vectors=np.unique([entry.reference_vector for entry in hip3.pool], axis=0),
        title=f"HiP3 pool on {args.env} (model rollouts)",
    )
    online_env = args.online_env or args.env
    hip3.finetune(online_env, n_timesteps, progress_bar=args.verbose > 0)
    hip3.save(os.path.join(folder, "hip3.zip"))
    os.makedirs(os.path.join(folder, "policies"), exist_ok=True)
    for i, model in enumerate(hip3.arm_models):
        model.save(os.path.join(folder, "policies", f"policy-{i}.zip"))
    frame = write_evaluations(folder, online_env, hip3.evaluations)
    plot_learning_curves({"HiP3": frame}, os.path.join(folder, "learning_curve.png"), title=f"HiP3 on {online_env}")
    steps = hip3.topk_steps + np.arange(len(hip3.bandit_probabilities))
    heatmap = os.path.join(folder, "bandit_heatmap.png")
    plot_bandit_heatmap(hip3.bandit_probabilities, heatmap, steps=steps, title=f"{hip3.bandit_name} selection on {online_env}")
    if args.verbose:
        print(f"Offline + online wall time {time.perf_counter() - start:.0f} s")
    return hip3.evaluations


def train_mosaic(args: argparse.Namespace, hyperparams: dict[str, Any], folder: str, dataset: OfflineDataset) -> list[dict]:
    from sb3_hip3.plots import plot_learning_curves

    n_timesteps = hyperparams.pop("n_timesteps")
    policy = hyperparams.pop("policy", "MlpPolicy")
    rollout_length = hyperparams.pop("rollout_length", 5)
    rollout_batch_size = hyperparams.pop("rollout_batch_size", 50)
    ensemble_kwargs = hyperparams.pop("ensemble_kwargs", {})
    eval_freq = hyperparams.pop("eval_freq", 10_000)
    n_eval_episodes = hyperparams.pop("n_eval_episodes", 10)
    env = gym.make(args.env)
    assert isinstance(env.observation_space, gym.spaces.Box) and isinstance(env.action_space, gym.spaces.Box)
    ensemble = ProbabilisticEnsemble(
        env.observation_space, env.action_space, seed=args.seed, device=args.device, **ensemble_kwargs
    )
    ensemble.fit(dataset, progress_bar=args.verbose > 0)
    ensemble.save(os.path.join(folder, "ensemble.pt"))
    model_env = ModelEnvVecEnv(
        ensemble, dataset.observations, env_id=args.env, horizon=rollout_length, n_envs=rollout_batch_size, seed=args.seed
    )
    hyperparams.setdefault("reward_bounds", (float(dataset.rewards.min()), float(dataset.rewards.max())))
    model = MOSAIC(policy, model_env, seed=args.seed, device=args.device, verbose=args.verbose, **hyperparams)
    model.set_logger(configure(folder, ["stdout", "csv", "tensorboard"] if args.verbose else ["csv", "tensorboard"]))
    # The real env only measures the learning curve; MOSAIC itself learns from the model alone.
    evaluation = EvaluationCallback(
        Monitor(gym.make(args.online_env or args.env)), args.env, eval_freq, n_eval_episodes, steps_per_call=rollout_batch_size
    )
    model.learn(n_timesteps * rollout_batch_size, callback=evaluation, progress_bar=args.verbose > 0)
    model.save(os.path.join(folder, "mosaic.zip"))
    frame = write_evaluations(folder, args.env, evaluation.records)
    plot_learning_curves({"MOSAIC": frame}, os.path.join(folder, "learning_curve.png"), x="online_steps")
    return evaluation.records


def train_sac(args: argparse.Namespace, hyperparams: dict[str, Any], folder: str) -> list[dict]:
    from sb3_hip3.plots import plot_learning_curves

    n_timesteps = hyperparams.pop("n_timesteps")
    policy = hyperparams.pop("policy", "MlpPolicy")
    eval_freq = hyperparams.pop("eval_freq", 1000)
    n_eval_episodes = hyperparams.pop("n_eval_episodes", 10)
    online_env = args.online_env or args.env
    model = SAC(policy, Monitor(gym.make(online_env)), seed=args.seed, device=args.device, verbose=args.verbose, **hyperparams)
    model.set_logger(configure(folder, ["stdout", "csv", "tensorboard"] if args.verbose else ["csv", "tensorboard"]))
    evaluation = EvaluationCallback(Monitor(gym.make(online_env)), online_env, eval_freq, n_eval_episodes)
    model.learn(n_timesteps, callback=evaluation, progress_bar=args.verbose > 0)
    model.save(os.path.join(folder, "sac.zip"))
    frame = write_evaluations(folder, online_env, evaluation.records)
    plot_learning_curves({"SAC": frame}, os.path.join(folder, "learning_curve.png"), title=f"SAC on {online_env}")
    return evaluation.records


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    overrides = {} if args.n_timesteps is None else {"n_timesteps": args.n_timesteps}
    try:
        hyperparams = load_hyperparams(args.algo, args.env, preset=args.preset, conf_file=args.conf_file, overrides=overrides)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    folder = run_folder(args.log_folder, args.algo, args.env)
    write_atomically(
        os.path.join(folder, "config.yml"), yaml.safe_dump({"args": vars(args), "hyperparams": _plain(hyperparams)})
    )
    if args.verbose:
        print(f"Run folder: {folder}")
    th.manual_seed(args.seed)
    np.random.seed(args.seed)
    if args.algo == "sac":
        records = train_sac(args, hyperparams, folder)
    else:
        dataset = resolve_dataset(args.dataset, args.env, args.preset, args.data_dir, args.seed, args.verbose)
        train = train_hip3 if args.algo == "hip3" else train_mosaic
        records = train(args, hyperparams, folder, dataset)
    final = records[-1]
    print(
        f"Final normalized score {final['normalized_score']:.1f} (return {final['return']:.1f}) after "
        f"{final['online_steps']} steps. Results and pictures in {folder}"
    )
    return 0


def _plain(value: Any) -> Any:
    """YAML-safe copy of the hyper-parameters (classes such as activation functions by name)."""
    if isinstance(value, dict):
        return {key: _plain(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return getattr(value, "__name__", repr(value))


if __name__ == "__main__":
    sys.exit(main())
