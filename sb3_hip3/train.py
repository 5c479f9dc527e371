"""
Train HiP3, MOSAIC, SAC or a baseline (MBPO, MOPO + MBPO, the linear-scalarization pool) from the command line, rl-zoo
style.

    python -m sb3_hip3.train --algo hip3 --env Hopper-v4 --dataset random --online-env HopperNovel-v4 --preset smoke

Each run gets its own folder ``<log-folder>/<algo>/<env>_<n>/`` holding ``config.yml`` (the hyper-parameters used),
the models (``pool.zip``, ``<algo>.zip`` and ``policies/*.zip`` for HiP3 and the LS pool; ``mopo.zip``, ``ensemble.pt``
and ``mopo_mbpo.zip`` for MOPO + MBPO; ``<algo>.zip`` otherwise), ``evaluations.csv`` (``online_steps, return,
normalized_score``), SB3 logs and PNGs (the learning curve; for the pools also their Pareto front and the bandit's
selection heat map). ``sac`` and ``mbpo`` learn from the online env alone and take no dataset.
"""

import argparse
import os
import sys
import time
from collections.abc import Callable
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
from sb3_hip3.baselines import MOPO_CONFIGS
from sb3_hip3.common.evaluation import EVALUATION_COLUMNS, EvaluationCallback, evaluation_seed
from sb3_hip3.common.families import env_family
from sb3_hip3.common.io import write_text_atomically
from sb3_hip3.common.parallel import EXECUTORS, check_executor
from sb3_hip3.common.pareto import reference_vectors
from sb3_hip3.data import DATASET_KINDS, OfflineDataset, load_dataset, make_dataset
from sb3_hip3.dynamics import ModelEnvVecEnv
from sb3_hip3.hip3.scale import dataset_objective_scale
from sb3_hip3.hyperparameters import PRESETS, load_hyperparams
from sb3_hip3.mosaic import MOSAIC
from sb3_hip3.recipes import fit_ensemble, learn_online, make_online_learner, make_pool_builder, train_mopo

ALGOS = ("hip3", "mosaic", "sac", "mbpo", "mopo_mbpo", "ls_pool")
#: Algorithms that learn from the online env alone; the others start from an offline dataset.
ONLINE_ALGOS = ("sac", "mbpo")
#: Names in the plots.
ALGO_NAMES = {
    "hip3": "HiP3",
    "mosaic": "MOSAIC",
    "sac": "SAC",
    "mbpo": "MBPO",
    "mopo_mbpo": "MOPO + MBPO",
    "ls_pool": "Linear scalarization",
}
#: SAC settings of ``mopo_mbpo`` that its offline MOPO stage shares with the online MBPO stage (the rest are MBPO's).
MOPO_SAC_KEYS = ("policy_kwargs", "learning_rate", "batch_size", "gamma", "tau", "ent_coef", "target_entropy")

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
    parser.add_argument(
        "--executor",
        choices=EXECUTORS,
        default="process",
        help="where HiP3's reference-vector jobs run: local processes or Ray tasks (RAY_ADDRESS: a cluster's)",
    )
    parser.add_argument("--device", default="auto")
    parser.add_argument("-v", "--verbose", type=int, default=1)
    args = parser.parse_args(argv)
    for env_id in filter(None, (args.env, args.online_env)):
        if env_id not in gym.registry:
            parser.error(f"unknown env id {env_id!r}")
    if args.executor == "ray":
        try:
            check_executor(args.executor)
        except ImportError as error:
            parser.error(str(error))
    if args.online_env is not None:
        # Before any offline work: policies trained on --env's data must be able to act in the online task.
        problem = online_task_mismatch(args.env, args.online_env)
        if problem is not None:
            parser.error(problem)
    return args


def _family_or_none(env_id: str) -> str | None:
    try:
        return env_family(env_id)
    except ValueError:
        return None


def online_task_mismatch(env_id: str, online_env_id: str) -> str | None:
    """Why a policy trained on ``env_id`` cannot be fine-tuned on ``online_env_id`` (other spaces or family), or None."""
    env, online = gym.make(env_id), gym.make(online_env_id)
    spaces_of = lambda e: (e.observation_space.shape, e.action_space.shape)  # noqa: E731
    mismatch = None
    if spaces_of(env) != spaces_of(online):
        mismatch = (
            f"--online-env {online_env_id} does not fit --env {env_id}: observation / action shapes "
            f"{spaces_of(online)} against {spaces_of(env)}"
        )
    elif _family_or_none(env_id) != _family_or_none(online_env_id):
        mismatch = f"--online-env {online_env_id} is not a task of {env_id}'s family ({_family_or_none(env_id)})"
    env.close()
    online.close()
    return mismatch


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


def write_evaluations(folder: str, env_id: str, records: list[dict[str, Any]]) -> pd.DataFrame:
    frame = pd.DataFrame(records, columns=list(EVALUATION_COLUMNS))
    write_text_atomically(os.path.join(folder, "evaluations.csv"), frame.to_csv(index=False))
    return frame


def dataset_kind(spec: str, dataset: OfflineDataset) -> str | None:
    """The D4RL kind of ``--dataset``: the kind itself, or the one a dataset file records in its metadata."""
    return spec if spec in DATASET_KINDS else dataset.metadata.get("kind")


def with_mopo_config(hyperparams: dict[str, Any], env_id: str, kind: str | None) -> dict[str, Any]:
    """
    ``hyperparams`` with MOPO's (h, lambda) of :data:`~sb3_hip3.baselines.MOPO_CONFIGS` for the dataset where the
    files leave ``offline_rollout_length`` or ``penalty_coef`` unset.

    :raises ValueError: when one is unset and MOPO has no config for the dataset.
    """
    missing = [key for key in ("offline_rollout_length", "penalty_coef") if key not in hyperparams]
    if not missing:
        return hyperparams
    config = MOPO_CONFIGS.get((env_family(env_id), str(kind)))
    if config is None:
        known = ", ".join(f"{family}-{name}" for family, name in MOPO_CONFIGS)
        raise ValueError(
            f"MOPO has no (h, lambda) for the {env_family(env_id)} dataset of kind {kind!r} (it has {known}): "
            f"set {' and '.join(missing)} in a --conf-file"
        )
    rollout_length, penalty_coef = config
    return {"offline_rollout_length": rollout_length, "penalty_coef": penalty_coef, **hyperparams}


def _log_formats(verbose: int) -> list[str]:
    return ["stdout", "csv", "tensorboard"] if verbose else ["csv", "tensorboard"]


def _learn_online(
    model: SAC,
    args: argparse.Namespace,
    folder: str,
    n_timesteps: int,
    eval_freq: int,
    n_eval_episodes: int,
    log_folder: str | None = None,
) -> list[dict]:
    """
    ``n_timesteps`` real steps of a SAC-based learner on the online env, its learning curve measured on a second
    instance; writes ``<algo>.zip``, ``evaluations.csv``, ``learning_curve.png`` and the SB3 logs (in ``log_folder``).
    """
    from sb3_hip3.plots import plot_learning_curves

    online_env = args.online_env or args.env
    records = learn_online(
        model,
        online_env,
        online_env,
        n_timesteps,
        eval_freq,
        n_eval_episodes,
        log_folder or folder,
        _log_formats(args.verbose),
        seed=args.seed,
        progress_bar=args.verbose > 0,
    )
    model.save(os.path.join(folder, f"{args.algo}.zip"))
    frame = write_evaluations(folder, online_env, records)
    name = ALGO_NAMES[args.algo]
    plot_learning_curves({name: frame}, os.path.join(folder, "learning_curve.png"), title=f"{name} on {online_env}")
    return records


def train_hip3(args: argparse.Namespace, hyperparams: dict[str, Any], folder: str, dataset: OfflineDataset) -> list[dict]:
    """HiP3, or the linear-scalarization pool (HiP3 with SAC per penalty): offline pool, then online."""
    from sb3_hip3.plots import plot_bandit_heatmap, plot_learning_curves, plot_pareto_front

    name = ALGO_NAMES[args.algo]
    n_timesteps = hyperparams.pop("n_timesteps")
    hyperparams.pop("policy", None)
    hip3 = make_pool_builder(
        args.algo,
        args.env,
        hyperparams,
        run_dir=folder,
        n_jobs=args.n_jobs,
        executor=args.executor,
        log_formats=("csv", "tensorboard"),
        seed=args.seed,
        device=args.device,
        verbose=args.verbose,
    )
    start = time.perf_counter()
    hip3.learn_offline(dataset, progress_bar=args.verbose > 0)
    assert hip3.pool is not None
    # In MOSAIC's normalized objective space, where the reference vectors' rays mean something; each policy in the
    # colour of the Eq. 3 vector its job trained toward (only MOSAIC learns toward them: a SAC pool gets no rays).
    vectors = reference_vectors(hip3.n_reference_vectors, hip3.tau_a, hip3.tau_b)
    plot_pareto_front(
        hip3.normalized_pool_objectives(),
        os.path.join(folder, "pareto_front.png"),
        reference_vectors=vectors if issubclass(hip3.pool_algorithm, MOSAIC) else None,
        title=f"{name} pool on {args.env} (model rollouts, normalized)",
        groups=[entry.info["reference_index"] for entry in hip3.pool],
    )
    online_env = args.online_env or args.env
    hip3.finetune(online_env, n_timesteps, progress_bar=args.verbose > 0)
    hip3.save(os.path.join(folder, f"{args.algo}.zip"))
    os.makedirs(os.path.join(folder, "policies"), exist_ok=True)
    for i, model in enumerate(hip3.arm_models):
        # Plain SB3 SAC zips: `SAC.load` reads them and acts as the fine-tuned policy does.
        policy = model.to_sac() if isinstance(model, MOSAIC) else model
        policy.save(os.path.join(folder, "policies", f"policy-{i}.zip"))
    frame = write_evaluations(folder, online_env, hip3.evaluations)
    plot_learning_curves({name: frame}, os.path.join(folder, "learning_curve.png"), title=f"{name} on {online_env}")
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
    progress_bar = args.verbose > 0
    ensemble = fit_ensemble(args.env, dataset, ensemble_kwargs, seed=args.seed, device=args.device, progress_bar=progress_bar)
    ensemble.save(os.path.join(folder, "ensemble.pt"))
    model_env = ModelEnvVecEnv(
        ensemble, dataset.observations, env_id=args.env, horizon=rollout_length, n_envs=rollout_batch_size, seed=args.seed
    )
    kappa, scale = dataset_objective_scale(ensemble, dataset, hyperparams.get("gamma", 0.99), hyperparams.get("kappa", 1.5))
    hyperparams.update(kappa=kappa)
    for key in ("reward_bounds", "utility_bounds", "horizon"):
        hyperparams.setdefault(key, getattr(scale, key))
    model = MOSAIC(policy, model_env, seed=args.seed, device=args.device, verbose=args.verbose, **hyperparams)
    model.set_logger(configure(folder, _log_formats(args.verbose)))
    # The real env only measures the learning curve; MOSAIC itself learns from the model alone.
    evaluation = EvaluationCallback(
        Monitor(gym.make(args.online_env or args.env)),
        args.env,
        eval_freq,
        n_eval_episodes,
        steps_per_call=rollout_batch_size,
        eval_seed=evaluation_seed(args.seed),
    )
    model.learn(n_timesteps * rollout_batch_size, callback=evaluation, progress_bar=args.verbose > 0)
    model.save(os.path.join(folder, "mosaic.zip"))
    frame = write_evaluations(folder, args.env, evaluation.records)
    plot_learning_curves({"MOSAIC": frame}, os.path.join(folder, "learning_curve.png"), x="online_steps")
    return evaluation.records


def train_online(args: argparse.Namespace, hyperparams: dict[str, Any], folder: str) -> list[dict]:
    """
    SAC or MBPO (``args.algo``) from scratch on the online env; MBPO's model is learned from the real steps alone,
    with ``--env``'s termination.
    """
    n_timesteps = hyperparams.pop("n_timesteps")
    policy = hyperparams.pop("policy", "MlpPolicy")
    eval_freq = hyperparams.pop("eval_freq", 1000)
    n_eval_episodes = hyperparams.pop("n_eval_episodes", 10)
    env = Monitor(gym.make(args.online_env or args.env))
    model = make_online_learner(
        args.algo, env, args.env, hyperparams, policy=policy, seed=args.seed, device=args.device, verbose=args.verbose
    )
    return _learn_online(model, args, folder, n_timesteps, eval_freq, n_eval_episodes)


def train_mopo_mbpo(args: argparse.Namespace, hyperparams: dict[str, Any], folder: str, dataset: OfflineDataset) -> list[dict]:
    """
    MOPO + MBPO: fit the ensemble on the dataset, train MOPO for ``offline_updates`` gradient updates on the penalized
    model env started from the dataset's states, then fine-tune that policy and the same ensemble online with MBPO.
    Offline logs go to ``offline/``, online ones to ``online/``.
    """
    n_timesteps = hyperparams.pop("n_timesteps")
    policy = hyperparams.pop("policy", "MlpPolicy")
    eval_freq = hyperparams.pop("eval_freq", 1000)
    n_eval_episodes = hyperparams.pop("n_eval_episodes", 10)
    offline_updates = hyperparams.pop("offline_updates")
    rollout_length = hyperparams.pop("offline_rollout_length")
    rollout_batch_size = hyperparams.pop("offline_rollout_batch_size")
    penalty_coef = hyperparams.pop("penalty_coef")
    offline_tau = hyperparams.pop("offline_tau", None)
    ensemble_kwargs = hyperparams.pop("ensemble_kwargs", {})
    common: dict[str, Any] = {"seed": args.seed, "device": args.device}
    fit_kwargs = hyperparams.get("model_fit_kwargs", {})
    ensemble = fit_ensemble(args.env, dataset, ensemble_kwargs, fit_kwargs, progress_bar=args.verbose > 0, **common)
    ensemble.save(os.path.join(folder, "ensemble.pt"))
    sac_kwargs = {key: hyperparams[key] for key in MOPO_SAC_KEYS if key in hyperparams}
    if offline_tau is not None:
        sac_kwargs["tau"] = offline_tau
    mopo = train_mopo(
        ensemble,
        dataset,
        args.env,
        rollout_length=rollout_length,
        rollout_batch_size=rollout_batch_size,
        penalty_coef=penalty_coef,
        updates=offline_updates,
        sac_kwargs=sac_kwargs,
        # As HiP3's offline jobs: no stdout tables (SB3 dumps every 4 of the many short model episodes), a progress bar.
        log_dir=os.path.join(folder, "offline"),
        log_formats=("csv", "tensorboard"),
        policy=policy,
        verbose=args.verbose,
        progress_bar=args.verbose > 0,
        **common,
    )
    mopo.save(os.path.join(folder, "mopo.zip"))
    online_env = Monitor(gym.make(args.online_env or args.env))
    model = make_online_learner(
        "mopo_mbpo", online_env, args.env, hyperparams, offline=(mopo, ensemble), verbose=args.verbose, **common
    )
    return _learn_online(model, args, folder, n_timesteps, eval_freq, n_eval_episodes, os.path.join(folder, "online"))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    overrides = {} if args.n_timesteps is None else {"n_timesteps": args.n_timesteps}
    try:
        hyperparams = load_hyperparams(args.algo, args.env, preset=args.preset, conf_file=args.conf_file, overrides=overrides)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    dataset = None
    if args.algo not in ONLINE_ALGOS:
        try:
            dataset = resolve_dataset(args.dataset, args.env, args.preset, args.data_dir, args.seed, args.verbose)
        except (FileNotFoundError, ValueError) as error:
            # A user error whose message names the file and the problem: one line, not a traceback.
            print(f"error: {error}", file=sys.stderr)
            return 2
    if args.algo == "mopo_mbpo":
        assert dataset is not None
        try:
            hyperparams = with_mopo_config(hyperparams, args.env, dataset_kind(args.dataset, dataset))
        except ValueError as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
    folder = run_folder(args.log_folder, args.algo, args.env)
    write_text_atomically(
        os.path.join(folder, "config.yml"), yaml.safe_dump({"args": vars(args), "hyperparams": _plain(hyperparams)})
    )
    if args.verbose:
        print(f"Run folder: {folder}")
    th.manual_seed(args.seed)
    np.random.seed(args.seed)
    if dataset is None:
        records = train_online(args, hyperparams, folder)
    else:
        trainers: dict[str, Callable[[argparse.Namespace, dict[str, Any], str, OfflineDataset], list[dict]]] = {
            "hip3": train_hip3,
            "mosaic": train_mosaic,
            "mopo_mbpo": train_mopo_mbpo,
            "ls_pool": train_hip3,
        }
        records = trainers[args.algo](args, hyperparams, folder, dataset)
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
