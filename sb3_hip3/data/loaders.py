"""
Read offline datasets from disk: this package's ``.npz``, D4RL hdf5 files and local Minari datasets.

All three give the same :class:`~sb3_hip3.data.dataset.OfflineDataset`. h5py and minari are optional
(``pip install sb3_hip3[extra]``) and only imported when such a file is read. Nothing is ever downloaded.
"""

import importlib
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_hip3.data.dataset import OfflineDataset

_NPZ_MAGIC = b"PK\x03\x04"
_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
_D4RL_REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")
_FILE_SUFFIXES = (".npz", ".hdf5", ".h5")


def make_env(env_id: str, **kwargs: Any) -> gym.Env:
    """
    ``gymnasium.make`` with an error that says what is wrong with the id instead of gymnasium's internals.

    :raises ValueError: for an id that is not registered or whose dependencies are missing.
    """
    try:
        return gym.make(env_id, **kwargs)
    except gym.error.Error as error:
        raise ValueError(f"Unknown or unavailable gymnasium env id {env_id!r}: {error}") from error


def env_spaces(env_id: str) -> tuple[spaces.Space, spaces.Space]:
    """The (observation space, action space) of a gymnasium env id."""
    env = make_env(env_id)
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def _require(module: str, purpose: str) -> Any:
    try:
        return importlib.import_module(module)
    except ImportError as error:
        raise ImportError(f"Reading {purpose} needs the optional package {module!r}: pip install sb3_hip3[extra]") from error


def from_d4rl(
    data: Mapping[str, Any],
    metadata: Mapping[str, Any] | None = None,
    keep_terminal_rows: bool = False,
) -> OfflineDataset:
    """
    Convert D4RL's arrays (as ``env.get_dataset()`` or a D4RL hdf5 file holds them) to an :class:`OfflineDataset`.

    With ``next_observations`` present they are used as they are, and the last row is made to end an episode.
    Without it, ``next_observations[i] = observations[i + 1]`` inside an episode, and never across an episode
    end: the row after an end is the next episode's first state, not a successor. So the rows whose successor
    the file does not hold are dropped, namely the last row of every episode (ended by ``terminals`` or
    ``timeouts``) and the last row of the file; the row before a dropped row becomes the end of its episode
    and is marked in ``timeouts``. Every kept row is then a true ``(s, a, r, s')`` transition, which a
    dynamics model needs (D4RL's ``qlearning_dataset`` instead pairs terminal rows with the next episode's
    first state, harmless only to learners that mask bootstrapping at terminals). Dropping terminal rows
    removes every ``terminals`` flag; ``keep_terminal_rows=True`` keeps them, with ``next_observations``
    copied from ``observations`` (the true successor is unknown), for value learners that need the
    termination signal and never read the next state of a terminal row.

    :param data: arrays by D4RL key: ``observations (N, obs_dim)``, ``actions (N, action_dim)``, ``rewards (N,)``,
        ``terminals (N,)``, ``timeouts (N,)``, optional ``next_observations (N, obs_dim)``; other keys are ignored.
    :param metadata: metadata for the result; ``dropped_rows`` (how many rows had no known successor) is added.
    :param keep_terminal_rows: see above; only used without ``next_observations``.
    :raises ValueError: listing the missing keys and the keys found, or naming a malformed key.
    """
    missing = [key for key in _D4RL_REQUIRED_KEYS if key not in data]
    if missing:
        raise ValueError(f"Missing D4RL key(s) {missing}; keys found: {sorted(data)}")
    metadata = dict(metadata or {})
    arrays = {key: np.asarray(data[key]) for key in (*_D4RL_REQUIRED_KEYS, "next_observations") if key in data}
    # Validate shapes and flags (and name a bad key) before any indexing below relies on them.
    flags = {key: OfflineDataset._convert(key, arrays[key]) for key in ("terminals", "timeouts")}
    observations = OfflineDataset._convert("observations", arrays["observations"])
    if len(observations) == 0:
        raise ValueError("Dataset key 'observations' is empty: a dataset needs at least one transition")
    if "next_observations" in arrays:
        metadata.setdefault("dropped_rows", 0)
        return OfflineDataset(
            observations=observations,
            actions=arrays["actions"],
            rewards=arrays["rewards"],
            next_observations=arrays["next_observations"],
            terminals=flags["terminals"],
            timeouts=_end_last_row(flags["terminals"], flags["timeouts"]),
            metadata=metadata,
        )
    for key in ("actions", "rewards", "terminals", "timeouts"):
        if len(arrays[key]) != len(observations):
            raise ValueError(
                f"Dataset keys 'observations' and {key!r} have different lengths: {len(observations)} != {len(arrays[key])}"
            )
    terminals, timeouts = flags["terminals"], flags["timeouts"]
    n_rows = len(observations)
    ends = terminals | timeouts
    ends[-1] = True
    successor_known = ~ends
    keep = successor_known | terminals if keep_terminal_rows else successor_known
    next_observations = observations[np.minimum(np.arange(n_rows) + 1, n_rows - 1)]
    next_observations[~successor_known] = observations[~successor_known]
    new_timeouts = timeouts & ~terminals
    # A kept row that continued into a dropped row now ends its episode.
    new_timeouts[:-1] |= keep[:-1] & successor_known[:-1] & ~keep[1:]
    metadata["dropped_rows"] = int(n_rows - keep.sum())
    if not keep.any():
        raise ValueError("No transition with a known next observation: every episode in the data is a single row")
    return OfflineDataset(
        observations=observations[keep],
        actions=arrays["actions"][keep],
        rewards=arrays["rewards"][keep],
        next_observations=next_observations[keep],
        terminals=terminals[keep],
        timeouts=new_timeouts[keep],
        metadata=metadata,
    )


def _end_last_row(terminals: np.ndarray, timeouts: np.ndarray) -> np.ndarray:
    timeouts = timeouts.copy()
    timeouts[-1] |= not terminals[-1]
    return timeouts


def from_minari(dataset: Any, metadata: Mapping[str, Any] | None = None) -> OfflineDataset:
    """
    Flatten a ``minari.MinariDataset`` with Box observation and action spaces into an :class:`OfflineDataset`.

    Each episode's ``observations`` (T + 1 rows) give ``observations[:-1]`` and ``next_observations[1:]``;
    ``terminals`` are Minari's ``terminations``, ``timeouts`` its ``truncations`` (when not also a termination),
    and the last step of every episode ends one even if Minari flags neither.

    :param dataset: a loaded ``minari.MinariDataset``.
    :param metadata: extra metadata; the Minari id, env id (from the dataset's env spec) and episode count are added.
    :raises ValueError: for non-Box spaces or an empty dataset.
    """
    observation_space, action_space = dataset.observation_space, dataset.action_space
    if not isinstance(observation_space, spaces.Box) or not isinstance(action_space, spaces.Box):
        raise ValueError(
            f"Minari dataset {dataset.id!r}: only Box observation and action spaces are supported, got "
            f"{observation_space} and {action_space}"
        )
    parts: dict[str, list[np.ndarray]] = {key: [] for key in ("obs", "next", "actions", "rewards", "terminals", "timeouts")}
    for episode in dataset.iterate_episodes():
        steps = len(episode.rewards)
        if steps == 0:
            continue
        observations = np.asarray(episode.observations).reshape(steps + 1, -1)
        terminals = np.asarray(episode.terminations, dtype=bool).reshape(steps)
        timeouts = np.asarray(episode.truncations, dtype=bool).reshape(steps) & ~terminals
        timeouts[-1] |= not terminals[-1]
        parts["obs"].append(observations[:-1])
        parts["next"].append(observations[1:])
        parts["actions"].append(np.asarray(episode.actions).reshape(steps, -1))
        parts["rewards"].append(np.asarray(episode.rewards).reshape(steps))
        parts["terminals"].append(terminals)
        parts["timeouts"].append(timeouts)
    if not parts["obs"]:
        raise ValueError(f"Minari dataset {dataset.id!r} holds no transitions")
    env_spec = dataset.env_spec
    info: dict[str, Any] = {"minari_id": dataset.id, "episodes": len(parts["obs"])}
    if env_spec is not None:
        info["env_id"] = env_spec.id
    info.update(metadata or {})
    return OfflineDataset(
        observations=np.concatenate(parts["obs"]),
        actions=np.concatenate(parts["actions"]),
        rewards=np.concatenate(parts["rewards"]),
        next_observations=np.concatenate(parts["next"]),
        terminals=np.concatenate(parts["terminals"]),
        timeouts=np.concatenate(parts["timeouts"]),
        metadata=info,
        observation_space=observation_space,
        action_space=action_space,
    )


def _read_d4rl_hdf5(path: Path, keep_terminal_rows: bool) -> OfflineDataset:
    h5py = _require("h5py", f"the hdf5 file {path}")
    with h5py.File(path, "r") as file:
        # Only top-level datasets are D4RL's arrays; groups such as infos/ and metadata/ are ignored.
        keys = sorted(key for key, item in file.items() if isinstance(item, h5py.Dataset))
        missing = [key for key in _D4RL_REQUIRED_KEYS if key not in keys]
        if missing:
            raise ValueError(f"{path}: not a D4RL hdf5 file, missing key(s) {missing}; keys found: {sorted(file.keys())}")
        data = {key: file[key][()] for key in keys}
    try:
        return from_d4rl(data, metadata={"source": str(path), "format": "d4rl-hdf5"}, keep_terminal_rows=keep_terminal_rows)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from error


def _minari_data_dir(path: Path) -> Path | None:
    """The folder holding Minari's ``metadata.json``, given a Minari dataset folder or its ``data`` folder."""
    for candidate in (path / "data", path):
        if (candidate / "metadata.json").is_file():
            return candidate
    return None


def _read_minari_dir(data_dir: Path) -> OfflineDataset:
    minari = _require("minari", f"the Minari dataset {data_dir}")
    try:
        dataset = minari.MinariDataset(data_dir)
    except (OSError, ValueError, KeyError) as error:
        raise ValueError(f"{data_dir}: not a readable Minari dataset ({error})") from error
    return from_minari(dataset, metadata={"source": str(data_dir), "format": "minari"})


def _read_minari_id(dataset_id: str) -> OfflineDataset:
    try:
        minari = importlib.import_module("minari")
    except ImportError as error:
        raise FileNotFoundError(
            f"No dataset file or folder at {dataset_id!r} (to read it as a Minari dataset id: pip install sb3_hip3[extra])"
        ) from error
    try:
        # download=False: only datasets already under MINARI_DATASETS_PATH (or ~/.minari/datasets) are read.
        dataset = minari.load_dataset(dataset_id, download=False)
    except FileNotFoundError as error:
        raise FileNotFoundError(
            f"{dataset_id!r} is neither a file or folder nor a local Minari dataset id ({error}); nothing is downloaded"
        ) from error
    return from_minari(dataset, metadata={"format": "minari"})


def load_dataset(
    path: str | os.PathLike,
    env_id: str | None = None,
    observation_space: spaces.Space | None = None,
    action_space: spaces.Space | None = None,
    keep_terminal_rows: bool = False,
) -> OfflineDataset:
    """
    Load an offline dataset, whatever its format, as an :class:`OfflineDataset`.

    The format is told by the content, not the file name:

    - this package's ``.npz`` (:meth:`OfflineDataset.save`, the datasets in ``shared/datasets``);
    - a D4RL hdf5 file (see :func:`from_d4rl` for how rows without a known next observation are handled);
    - a Minari dataset folder (the one holding ``data/``), its ``data/`` folder or its ``main_data.hdf5``;
    - a Minari dataset id, read from the local Minari folder only (``MINARI_DATASETS_PATH``), never downloaded.

    :param path: file, folder or Minari dataset id.
    :param env_id: gymnasium id whose spaces the data is checked against (unless the spaces are given); it is
        also recorded as ``metadata["env_id"]`` when the file records none.
    :param observation_space: Box the observations must match in shape.
    :param action_space: Box the actions must match in shape and stay within.
    :param keep_terminal_rows: for D4RL files without ``next_observations`` only, see :func:`from_d4rl`.
    :raises FileNotFoundError: if nothing exists at ``path`` (and, for an id, no local Minari dataset has it).
    :raises ValueError: naming the file and the problem: unknown format, missing keys (the keys found are
        listed), malformed arrays or a mismatch with the spaces.
    :raises ImportError: if the format needs h5py or minari and it is not installed.
    """
    source = Path(path)
    if source.is_dir():
        data_dir = _minari_data_dir(source)
        if data_dir is None:
            raise ValueError(f"{source}: a folder, but not a Minari dataset (no metadata.json in it or in its data/ folder)")
        dataset = _read_minari_dir(data_dir)
    elif source.is_file():
        with open(source, "rb") as file:
            magic = file.read(8)
        if magic.startswith(_NPZ_MAGIC):
            dataset = OfflineDataset.load(source)
        elif magic == _HDF5_MAGIC:
            if source.name == "main_data.hdf5" and (source.parent / "metadata.json").is_file():
                dataset = _read_minari_dir(source.parent)
            else:
                dataset = _read_d4rl_hdf5(source, keep_terminal_rows)
        else:
            raise ValueError(f"{source}: unknown dataset format (neither .npz, hdf5 nor a Minari dataset folder)")
    elif source.suffix in _FILE_SUFFIXES or source.is_absolute() or str(path).startswith("."):
        raise FileNotFoundError(f"No dataset file at {source}")
    else:
        dataset = _read_minari_id(str(path))

    if env_id is not None:
        if observation_space is None and action_space is None:
            observation_space, action_space = env_spaces(env_id)
        if dataset.env_id is None:
            dataset.metadata["env_id"] = env_id
    if observation_space is not None or action_space is not None:
        try:
            dataset.check_spaces(observation_space, action_space)
        except ValueError as error:
            raise ValueError(f"{source}: {error}") from error
    return dataset
