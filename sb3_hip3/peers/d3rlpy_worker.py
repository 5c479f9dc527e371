"""
Worker of ``sb3_hip3.peers.d3rlpy_peer``: d3rlpy 2.8's Cal-QL or IQL, offline on our ``.npz`` dataset, then online.

Run by the d3rlpy venv's python as a script (``python -I d3rlpy_worker.py --algo calql --dataset data.npz ...``). That
venv has d3rlpy, torch, gymnasium 1.0.0 and MuJoCo but neither sb3_hip3's dependencies nor sb3_hip3 itself, so this
file imports nothing from the package: it loads ``sb3_hip3/envs/novel.py`` (gymnasium and MuJoCo only) by file path
for the novel tasks and repeats D4RL's reference returns. Everything above :func:`build_algo` imports no d3rlpy, so
the tests load this file by path in sb3_hip3's own environment.

The protocol is the benchmark's: ``--offline-steps`` gradient updates on the dataset, then ``--online-steps`` real
steps on ``--task-env-id`` with ``--updates-per-step`` updates each, and every ``--eval-freq`` online steps (and before
the first and after the last) the mean return of ``--n-eval-episodes`` deterministic episodes on the task env. Each
evaluation rewrites ``--out-csv`` (``online_steps,return,return_std,normalized_score``) atomically.
"""

import argparse
import csv
import importlib.util
import os
import re
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

import gymnasium as gym
import numpy as np

#: Our ``.npz`` dataset's arrays (``sb3_hip3.data.DATASET_KEYS``).
DATASET_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")
#: The CSV's columns (``sb3_hip3.common.evaluation.EVALUATION_COLUMNS``).
RECORD_COLUMNS = ("online_steps", "return", "return_std", "normalized_score")
#: D4RL's (random, expert) reference returns, a copy of ``sb3_hip3/common/scores.py``'s ``REFERENCE_RETURNS``
#: (this script cannot import sb3_hip3; tests/test_peers.py checks that the two agree).
REFERENCE_RETURNS: dict[str, tuple[float, float]] = {
    "hopper": (-20.272305, 3234.3),
    "halfcheetah": (-280.178953, 12135.0),
    "walker2d": (1.629008, 4592.3),
}
#: ``sb3_hip3/envs/novel.py``, relative to this file.
NOVEL_MODULE_PATH = Path(__file__).resolve().parents[1] / "envs" / "novel.py"
#: Online updates start after this many steps at the earliest (and after one full episode): d3rlpy's mixed buffer
#: samples from the online buffer, which is empty at the first step (``high <= 0`` in ``np.random.randint``).
MIN_UPDATE_START_STEP = 1000
#: d3rlpy's default FIFO capacity; raised when the dataset plus the online steps would not fit.
BUFFER_LIMIT = 1_000_000

_FAMILY_PATTERN = re.compile(r"^(hopper|halfcheetah|walker2d)", re.IGNORECASE)
_NOVEL_MODULE_NAME = "_sb3_hip3_envs_novel"


def log(message: str) -> None:
    """One line of the worker's log (its stdout, which the runner sends to a file)."""
    print(f"[d3rlpy_worker {time.strftime('%H:%M:%S')}] {message}", flush=True)


# ====================================================================== scores and records


def env_family(env_id: str) -> str:
    """``"Hopper-v4"``, ``"HopperNovel-v4"`` -> ``"hopper"`` (as ``sb3_hip3.common.families.env_family``)."""
    match = _FAMILY_PATTERN.match(env_id.split("/")[-1].replace("_", "").replace("-", ""))
    if match is None:
        raise ValueError(f"Unknown env family for {env_id!r}: expected one of {', '.join(REFERENCE_RETURNS)}")
    return match.group(1).lower()


def normalized_score(env_id: str, mean_return: float) -> float:
    """D4RL normalized score ``100 * (return - random) / (expert - random)`` of an undiscounted return."""
    random_return, expert_return = REFERENCE_RETURNS[env_family(env_id)]
    return 100.0 * (mean_return - random_return) / (expert_return - random_return)


def make_record(online_steps: int, returns: Sequence[float], env_id: str) -> dict[str, Any]:
    """An evaluation record as ``EvaluationCallback`` makes it: mean, population std and normalized score."""
    mean_return = float(np.mean(returns))
    return {
        "online_steps": int(online_steps),
        "return": mean_return,
        "return_std": float(np.std(returns)),
        "normalized_score": float(normalized_score(env_id, mean_return)),
    }


def write_records_csv(path: str | os.PathLike, records: Sequence[Mapping[str, Any]]) -> None:
    """Write the records as CSV with :data:`RECORD_COLUMNS` (floats at full precision), replacing ``path`` atomically."""
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent)
    try:
        with os.fdopen(fd, "w", newline="") as file:
            writer = csv.writer(file)
            writer.writerow(RECORD_COLUMNS)
            for record in records:
                writer.writerow([repr(int(record["online_steps"]))] + [repr(float(record[key])) for key in RECORD_COLUMNS[1:]])
        # mkstemp's file is private (0600): give the result the umask's mode, as any new file (the worker runs in its own
        # venv and cannot import sb3_hip3.common.io).
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp_name, 0o666 & ~mask)
        os.replace(tmp_name, final)
    finally:
        Path(tmp_name).unlink(missing_ok=True)


# ====================================================================== the dataset


def load_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The six arrays of our ``.npz`` dataset format (``OfflineDataset.save``); ``metadata`` is ignored."""
    with np.load(path, allow_pickle=False) as archive:
        missing = [key for key in DATASET_KEYS if key not in archive.files]
        if missing:
            raise ValueError(f"{path}: missing dataset key(s) {missing}; keys found: {sorted(archive.files)}")
        return {key: archive[key] for key in DATASET_KEYS}


def episode_ends(data: Mapping[str, np.ndarray]) -> np.ndarray:
    """
    Shape ``(N,)`` bool: where an episode ends in our layout.

    At ``terminals | timeouts``, at the last row, and wherever ``next_observations[i] != observations[i + 1]`` (a cut in
    the data without a flag, which would otherwise make d3rlpy bootstrap from the wrong state).
    """
    ends = np.asarray(data["terminals"], dtype=bool) | np.asarray(data["timeouts"], dtype=bool)
    observations, next_observations = np.asarray(data["observations"]), np.asarray(data["next_observations"])
    ends[:-1] |= np.any(next_observations[:-1] != observations[1:], axis=1)
    ends[-1] = True
    return ends


def to_d3rlpy_arrays(data: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """
    Our flat transitions as the arrays of ``d3rlpy.dataset.MDPDataset(observations, actions, rewards, terminals,
    timeouts)``, losing no transition.

    d3rlpy stores episodes as observation sequences: row ``i``'s next observation is row ``i + 1``'s observation, and
    the last row of an episode is a transition of its own only if the episode terminated (its next observation is then
    irrelevant). So each terminated episode is kept as it is (``terminals`` set on its last row), and each episode that
    ends otherwise gets one padding row after its last: observation ``next_observations[last]``, zero action, zero
    reward, ``timeouts`` set. d3rlpy drops that row as a transition of its own, so it sees exactly our ``N``
    transitions, each with its own ``next_observations``; the zero reward leaves returns-to-go (Cal-QL) unchanged.

    :param data: our six arrays (:data:`DATASET_KEYS`).
    :return: ``observations`` ``(M, obs_dim)``, ``actions`` ``(M, action_dim)``, ``rewards`` ``(M,)``, ``terminals`` and
        ``timeouts`` ``(M,)``, all float32, with ``M = N + number of non-terminated episodes``.
    """
    observations = np.asarray(data["observations"], dtype=np.float32)
    actions = np.asarray(data["actions"], dtype=np.float32)
    ends = episode_ends(data)
    terminated = ends & np.asarray(data["terminals"], dtype=bool)
    padded = ends & ~terminated
    n_rows = len(observations) + int(padded.sum())
    rows = np.arange(len(observations)) + np.concatenate(([0], np.cumsum(padded)[:-1]))
    padding_rows = rows[padded] + 1
    arrays = {
        "observations": np.zeros((n_rows, observations.shape[1]), dtype=np.float32),
        "actions": np.zeros((n_rows, actions.shape[1]), dtype=np.float32),
        "rewards": np.zeros(n_rows, dtype=np.float32),
        "terminals": np.zeros(n_rows, dtype=np.float32),
        "timeouts": np.zeros(n_rows, dtype=np.float32),
    }
    arrays["observations"][rows] = observations
    arrays["observations"][padding_rows] = np.asarray(data["next_observations"], dtype=np.float32)[padded]
    arrays["actions"][rows] = actions
    arrays["rewards"][rows] = np.asarray(data["rewards"], dtype=np.float32)
    arrays["terminals"][rows[terminated]] = 1.0
    arrays["timeouts"][padding_rows] = 1.0
    return arrays


# ====================================================================== envs and evaluation


def load_novel_module(path: str | os.PathLike = NOVEL_MODULE_PATH) -> ModuleType:
    """``sb3_hip3/envs/novel.py`` imported by file path (it needs gymnasium and MuJoCo only), without the package."""
    if _NOVEL_MODULE_NAME in sys.modules:
        return sys.modules[_NOVEL_MODULE_NAME]
    spec = importlib.util.spec_from_file_location(_NOVEL_MODULE_NAME, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"Cannot load the novel-task envs from {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[_NOVEL_MODULE_NAME] = module
    spec.loader.exec_module(module)
    return module


def register_novel_envs(module: ModuleType) -> None:
    """Register ``HopperNovel-v4`` ... from the loaded ``novel.py`` as ``sb3_hip3.envs.register_novel_envs`` does."""
    for env_id in module.NOVEL_ENV_IDS.values():
        if env_id not in gym.registry:
            entry_point = getattr(module, f"{env_id.split('-')[0]}Env")  # "HopperNovel-v4" -> HopperNovelEnv
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=1000)


def make_env(env_id: str) -> gym.Env:
    """``gym.make(env_id)``, registering the novel tasks first when ``env_id`` is one of them."""
    if "Novel" in env_id:
        register_novel_envs(load_novel_module())
    return gym.make(env_id)


def evaluate(act: Callable[[np.ndarray], np.ndarray], env: gym.Env, n_episodes: int, seed: int | None = None) -> list[float]:
    """
    Undiscounted returns of ``n_episodes`` episodes of ``act`` (observation -> action) on ``env``.

    With ``seed``, the env is reseeded first and the episodes start from the same states as sb3_hip3's
    ``EvaluationCallback`` with that ``eval_seed`` (a seeded reset, then one plain reset per episode).
    """
    if seed is not None:
        env.reset(seed=seed)
    returns = []
    for _ in range(n_episodes):
        observation, _ = env.reset()
        episode_return, done = 0.0, False
        while not done:
            observation, reward, terminated, truncated, _ = env.step(act(observation))
            episode_return += float(reward)
            done = terminated or truncated
        returns.append(episode_return)
    return returns


def update_start_step(env: gym.Env) -> int:
    """Online steps before the first update: :data:`MIN_UPDATE_START_STEP`, or one full episode if that is longer."""
    max_episode_steps = env.spec.max_episode_steps if env.spec is not None else None
    return max(MIN_UPDATE_START_STEP, max_episode_steps or 0)


# ====================================================================== d3rlpy


def build_algo(algo: str, offline_steps: int, hidden_sizes: Sequence[int] | None = None) -> Any:
    """
    Cal-QL or IQL with d3rlpy's settings for the D4RL MuJoCo tasks (its ``reproductions/``), on the CPU.

    - Cal-QL: ``reproductions/offline/cql.py``'s CQL settings (Cal-QL is CQL with the calibrated regularizer and
      d3rlpy publishes no MuJoCo Cal-QL script): learning rates 1e-4 (actor, temperature) / 3e-4 (critic, alpha),
      initial alpha e, alpha threshold 10, conservative weight 5, 10 action samples, batch 256, (256, 256) networks.
    - IQL: ``reproductions/offline/iql.py``: learning rates 3e-4, expectile 0.7, inverse temperature 3, max weight 100,
      batch 256, rewards scaled by 1000 / (max - min episode return of the dataset), the actor's learning rate
      cosine-annealed over the offline updates (reset to 3e-4 for the online stage, as
      ``reproductions/finetuning/iql_finetune.py`` does).

    :param hidden_sizes: replaces the hidden layers of every network (actor, critics, IQL's value function).
    """
    import d3rlpy

    encoder = d3rlpy.models.VectorEncoderFactory(list(hidden_sizes) if hidden_sizes is not None else [256, 256])
    if algo == "calql":
        return d3rlpy.algos.CalQLConfig(
            actor_learning_rate=1e-4,
            critic_learning_rate=3e-4,
            temp_learning_rate=1e-4,
            alpha_learning_rate=3e-4,
            initial_alpha=float(np.e),
            actor_encoder_factory=encoder,
            critic_encoder_factory=encoder,
            batch_size=256,
            n_action_samples=10,
            alpha_threshold=10.0,
            conservative_weight=5.0,
        ).create(device="cpu:0")
    if algo == "iql":
        return d3rlpy.algos.IQLConfig(
            actor_learning_rate=3e-4,
            critic_learning_rate=3e-4,
            actor_optim_factory=d3rlpy.optimizers.AdamFactory(
                lr_scheduler_factory=d3rlpy.optimizers.CosineAnnealingLRFactory(T_max=offline_steps)
            ),
            actor_encoder_factory=encoder,
            critic_encoder_factory=encoder,
            value_encoder_factory=encoder,
            batch_size=256,
            weight_temp=3.0,
            max_weight=100.0,
            expectile=0.7,
            reward_scaler=d3rlpy.preprocessing.ReturnBasedRewardScaler(multiplier=1000.0),
        ).create(device="cpu:0")
    raise ValueError(f"Unknown d3rlpy algorithm {algo!r}: expected 'calql' or 'iql'")


def _plain_d3rlpy_logs() -> None:
    # d3rlpy configures structlog's console renderer with ANSI colours, which only clutter a log file.
    import structlog

    processors = list(structlog.get_config()["processors"])
    structlog.configure(processors=[*processors[:-1], structlog.dev.ConsoleRenderer(colors=False)])


def run(args: argparse.Namespace) -> None:
    """Offline training, then online fine-tuning with evaluations written to ``args.out_csv``."""
    import d3rlpy
    import torch

    _plain_d3rlpy_logs()
    torch.set_num_threads(1)
    d3rlpy.seed(args.seed)
    data = load_npz(args.dataset)
    arrays = to_d3rlpy_arrays(data)
    env, eval_env = make_env(args.task_env_id), make_env(args.task_env_id)
    obs_dim, action_dim = data["observations"].shape[1], data["actions"].shape[1]
    if (obs_dim,) != env.observation_space.shape or (action_dim,) != env.action_space.shape:
        raise ValueError(
            f"{args.dataset}: observations/actions of sizes {obs_dim}/{action_dim} do not fit {args.task_env_id}'s "
            f"spaces {env.observation_space.shape}/{env.action_space.shape}"
        )
    env.reset(seed=args.seed)
    dataset = d3rlpy.dataset.MDPDataset(**arrays)
    log(
        f"d3rlpy {d3rlpy.__version__}, gymnasium {gym.__version__}: {args.algo} on {args.dataset} "
        f"({dataset.transition_count} transitions, {dataset.size()} episodes), task {args.task_env_id}"
    )
    algo = build_algo(args.algo, args.offline_steps, args.hidden_sizes)
    logger_adapter = d3rlpy.logging.FileAdapterFactory(root_dir=args.log_dir)
    start = time.perf_counter()
    algo.fit(
        dataset,
        n_steps=args.offline_steps,
        n_steps_per_epoch=args.offline_steps,
        logging_strategy=d3rlpy.LoggingStrategy.STEPS,
        logging_steps=min(args.offline_steps, 10_000),
        logger_adapter=logger_adapter,
        experiment_name=f"{args.algo}_offline",
        show_progress=False,
    )
    log(f"offline: {args.offline_steps} updates in {time.perf_counter() - start:.1f} s")
    if args.algo == "iql":
        actor_optim = algo.impl._modules.actor_optim  # the finetuning reproduction's reset of the annealed rate
        actor_optim._lr_scheduler = None
        for group in actor_optim.optim.param_groups:
            group["lr"] = algo.config.actor_learning_rate

    records: list[dict[str, Any]] = []

    def evaluate_now(online_steps: int) -> None:
        returns = evaluate(
            lambda obs: algo.predict(np.asarray(obs, dtype=np.float32)[None])[0],
            eval_env,
            args.n_eval_episodes,
            seed=args.eval_seed,
        )
        records.append(make_record(online_steps, returns, args.env_id))
        write_records_csv(args.out_csv, records)
        record = records[-1]
        log(f"eval at {online_steps} online steps: return {record['return']:.1f}, score {record['normalized_score']:.1f}")

    def callback(_algo: Any, _epoch: int, total_step: int) -> None:
        if total_step % args.eval_freq == 0 or total_step == args.online_steps:
            evaluate_now(total_step)

    evaluate_now(0)
    online_buffer = d3rlpy.dataset.create_fifo_replay_buffer(
        limit=max(BUFFER_LIMIT, len(arrays["rewards"]) + args.online_steps), env=env
    )
    if args.algo == "calql":
        # Cal-QL's recipe (reproductions/finetuning/cal_ql_finetune.py): half of each batch from the dataset.
        buffer: Any = d3rlpy.dataset.MixedReplayBuffer(online_buffer, dataset, secondary_mix_ratio=0.5)
    else:
        # IQL's recipe (reproductions/finetuning/iql_finetune.py): one FIFO buffer that starts with the dataset.
        for episode in dataset.episodes:
            online_buffer.append_episode(episode)
        buffer = online_buffer
    n_steps_per_epoch = min(args.eval_freq, args.online_steps)
    start = time.perf_counter()
    algo.fit_online(
        env,
        buffer=buffer,
        n_steps=args.online_steps,
        n_steps_per_epoch=n_steps_per_epoch,
        n_updates=args.updates_per_step,
        update_start_step=update_start_step(env),
        save_interval=max(1, args.online_steps // n_steps_per_epoch),
        experiment_name=f"{args.algo}_online",
        logger_adapter=logger_adapter,
        show_progress=False,
        callback=callback,
    )
    log(f"online: {args.online_steps} steps in {time.perf_counter() - start:.1f} s (evaluations included)")


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--algo", choices=("calql", "iql"), required=True)
    parser.add_argument("--dataset", required=True, help="our .npz dataset")
    parser.add_argument("--env-id", required=True, help="the env the data comes from (normalized score)")
    parser.add_argument("--task-env-id", required=True, help="the env fine-tuned and evaluated on")
    parser.add_argument("--offline-steps", type=int, required=True)
    parser.add_argument("--online-steps", type=int, required=True)
    parser.add_argument("--eval-freq", type=int, required=True)
    parser.add_argument("--n-eval-episodes", type=int, required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-seed", type=int, default=None, help="reseed the eval env before every evaluation")
    parser.add_argument("--updates-per-step", type=int, default=1)
    parser.add_argument("--hidden-sizes", type=int, nargs="+", default=None)
    parser.add_argument("--out-csv", required=True)
    parser.add_argument("--log-dir", required=True, help="d3rlpy's logs and saved models")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    run(parse_args(argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
