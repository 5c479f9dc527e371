"""The in-memory offline dataset: D4RL's flat transition arrays plus metadata, validated on construction."""

import hashlib
import json
import os
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_hip3.common.io import atomic_path

#: The arrays every dataset holds, in D4RL's names; ``metadata`` is stored beside them.
DATASET_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")

_FLOAT_KEYS = ("observations", "actions", "rewards", "next_observations")
_BOOL_KEYS = ("terminals", "timeouts")
_NDIM = {"observations": 2, "actions": 2, "rewards": 1, "next_observations": 2, "terminals": 1, "timeouts": 1}

# Actions stored as float32 after an affine unscaling may overshoot the Box bounds by a few ulps.
_ACTION_BOUND_TOLERANCE = 1e-5


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (Path, os.PathLike)):
        return os.fspath(value)
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


def _normalize_metadata(metadata: Mapping[str, Any] | None) -> dict[str, Any]:
    # Round-tripping through JSON now makes the in-memory metadata equal to what save() then load() returns.
    if metadata is None:
        return {}
    try:
        normalized = json.loads(json.dumps(dict(metadata), default=_json_default))
    except (TypeError, ValueError) as error:
        raise ValueError(f"metadata must be JSON serializable: {error}") from error
    return normalized


@dataclass(eq=False)
class OfflineDataset:
    """
    Flat offline RL transitions in D4RL's layout, validated on construction.

    Row ``i`` is the transition ``(observations[i], actions[i], rewards[i], next_observations[i])``.
    ``terminals[i]`` marks a true environment termination (no bootstrapping from ``next_observations[i]``),
    ``timeouts[i]`` an episode end without termination (time limit, dataset end, cut in the data).
    An episode ends at ``terminals | timeouts``; the last row always ends one.

    :param observations: shape ``(N, obs_dim)``, float32, in the env's observation units.
    :param actions: shape ``(N, action_dim)``, float32, in the env's action units (not rescaled to [-1, 1]).
    :param rewards: shape ``(N,)``, float32, the env's reward for each transition.
    :param next_observations: shape ``(N, obs_dim)``, float32, the observation after ``actions[i]``.
    :param terminals: shape ``(N,)``, bool.
    :param timeouts: shape ``(N,)``, bool.
    :param metadata: JSON-serializable information (env id, kind, seed, behaviour score ...).
    :param observation_space: if given, the observation shape is checked against it.
    :param action_space: if given, the action shape and bounds are checked against it.
    :raises ValueError: naming the offending key, for a missing array, a wrong number of dimensions,
        mismatched lengths, non-finite values, flags other than 0/1 or a mismatch with the given spaces.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)
    observation_space: spaces.Box | None = None
    action_space: spaces.Box | None = None

    def __post_init__(self) -> None:
        for key in DATASET_KEYS:
            setattr(self, key, self._convert(key, getattr(self, key)))
        self._check_shapes()
        self._check_finite()
        self.metadata = _normalize_metadata(self.metadata)
        if self.observation_space is not None or self.action_space is not None:
            self.check_spaces(self.observation_space, self.action_space)

    @staticmethod
    def _convert(key: str, value: Any) -> np.ndarray:
        if value is None:
            raise ValueError(f"Missing dataset key {key!r}")
        array = np.asarray(value)
        if array.ndim != _NDIM[key]:
            expected = "(N,)" if _NDIM[key] == 1 else "(N, dim)"
            raise ValueError(f"Dataset key {key!r} must have {_NDIM[key]} dimension(s) {expected}, got shape {array.shape}")
        if key in _BOOL_KEYS:
            if array.dtype == np.bool_:
                return array
            if not (np.issubdtype(array.dtype, np.number) and np.isin(array, (0, 1)).all()):
                raise ValueError(f"Dataset key {key!r} must hold booleans or 0/1 values, got dtype {array.dtype}")
            return array.astype(np.bool_)
        if not (np.issubdtype(array.dtype, np.number) or array.dtype == np.bool_):
            raise ValueError(f"Dataset key {key!r} must be numeric, got dtype {array.dtype}")
        # Values beyond float32's range become inf here, which the finiteness check then reports by key.
        with np.errstate(over="ignore"):
            return np.ascontiguousarray(array, dtype=np.float32)

    def _check_shapes(self) -> None:
        n_rows = len(self.observations)
        if n_rows == 0:
            raise ValueError("Dataset key 'observations' is empty: a dataset needs at least one transition")
        for key in DATASET_KEYS[1:]:
            if len(getattr(self, key)) != n_rows:
                raise ValueError(
                    f"Dataset keys 'observations' and {key!r} have different lengths: {n_rows} != {len(getattr(self, key))}"
                )
        if self.next_observations.shape[1] != self.observations.shape[1]:
            raise ValueError(
                f"Dataset keys 'observations' and 'next_observations' have different widths: "
                f"{self.observations.shape[1]} != {self.next_observations.shape[1]}"
            )

    def _check_finite(self) -> None:
        for key in _FLOAT_KEYS:
            array = getattr(self, key)
            bad_rows = ~np.isfinite(array.reshape(len(array), -1)).all(axis=1)
            if bad_rows.any():
                first = int(np.flatnonzero(bad_rows)[0])
                raise ValueError(
                    f"Dataset key {key!r} has non-finite values (NaN or inf) in {int(bad_rows.sum())} of {len(array)} rows "
                    f"(first at row {first})"
                )

    def check_spaces(self, observation_space: spaces.Space | None = None, action_space: spaces.Space | None = None) -> None:
        """
        Check the data against an environment's spaces and remember the spaces that pass.

        :param observation_space: a ``gymnasium.spaces.Box`` whose shape must be ``(obs_dim,)``.
        :param action_space: a ``gymnasium.spaces.Box`` whose shape must be ``(action_dim,)``; actions may leave
            its bounds by at most ``1e-5 * (1 + |bound|)``.
        :raises ValueError: naming the key, the data's shape and the space's shape, or the number of rows
            whose actions leave the bounds.
        """
        if observation_space is not None:
            if not isinstance(observation_space, spaces.Box):
                raise ValueError(f"Only Box observation spaces are supported, got {observation_space}")
            for key in ("observations", "next_observations"):
                row_shape = getattr(self, key).shape[1:]
                if row_shape != observation_space.shape:
                    raise ValueError(
                        f"Dataset key {key!r} has rows of shape {row_shape}, but the observation space has shape "
                        f"{observation_space.shape}"
                    )
            self.observation_space = observation_space
        if action_space is not None:
            if not isinstance(action_space, spaces.Box):
                raise ValueError(f"Only Box action spaces are supported, got {action_space}")
            if self.actions.shape[1:] != action_space.shape:
                raise ValueError(
                    f"Dataset key 'actions' has rows of shape {self.actions.shape[1:]}, but the action space has shape "
                    f"{action_space.shape}"
                )
            low, high = action_space.low.astype(np.float64), action_space.high.astype(np.float64)
            actions = self.actions.astype(np.float64)
            outside = (actions < low - _ACTION_BOUND_TOLERANCE * (1 + np.abs(low))) | (
                actions > high + _ACTION_BOUND_TOLERANCE * (1 + np.abs(high))
            )
            bad_rows = outside.any(axis=1)
            if bad_rows.any():
                first = int(np.flatnonzero(bad_rows)[0])
                raise ValueError(
                    f"Dataset key 'actions' leaves the action space bounds [{action_space.low}, {action_space.high}] in "
                    f"{int(bad_rows.sum())} of {len(self)} rows (first at row {first}: {self.actions[first]})"
                )
            self.action_space = action_space

    def __len__(self) -> int:
        return len(self.observations)

    def __repr__(self) -> str:
        return (
            f"OfflineDataset(transitions={len(self)}, episodes={self.n_episodes}, obs_dim={self.obs_dim}, "
            f"action_dim={self.action_dim}, env_id={self.env_id!r}, kind={self.metadata.get('kind')!r})"
        )

    @property
    def obs_dim(self) -> int:
        """Size of one observation vector."""
        return int(self.observations.shape[1])

    @property
    def action_dim(self) -> int:
        """Size of one action vector."""
        return int(self.actions.shape[1])

    @property
    def env_id(self) -> str | None:
        """The gymnasium id the data came from, if the metadata records one (``env_id``, or ``env`` in older files)."""
        env_id = self.metadata.get("env_id", self.metadata.get("env"))
        return None if env_id is None else str(env_id)

    def episode_ends(self) -> np.ndarray:
        """Shape ``(N,)`` bool: ``terminals | timeouts``, with the last row always ``True``."""
        ends = self.terminals | self.timeouts
        ends[-1] = True
        return ends

    @property
    def n_episodes(self) -> int:
        """Number of episodes (a partial episode at either end of the data counts as one)."""
        return int(self.episode_ends().sum())

    def _episode_starts(self) -> np.ndarray:
        return np.concatenate(([0], np.flatnonzero(self.episode_ends())[:-1] + 1))

    def episode_returns(self) -> np.ndarray:
        """Shape ``(n_episodes,)`` float64: the undiscounted sum of rewards of each episode, in data order."""
        return np.add.reduceat(self.rewards.astype(np.float64), self._episode_starts())

    def episode_lengths(self) -> np.ndarray:
        """Shape ``(n_episodes,)`` int: the number of transitions of each episode, in data order."""
        return np.diff(np.append(self._episode_starts(), len(self)))

    def to_dict(self) -> dict[str, np.ndarray]:
        """The six arrays by D4RL key (the arrays themselves, not copies)."""
        return {key: getattr(self, key) for key in DATASET_KEYS}

    @classmethod
    def from_dict(
        cls,
        data: Mapping[str, Any],
        metadata: Mapping[str, Any] | None = None,
        observation_space: spaces.Box | None = None,
        action_space: spaces.Box | None = None,
    ) -> "OfflineDataset":
        """
        Build a dataset from a mapping holding (at least) the six D4RL keys; other keys are ignored.

        :raises ValueError: listing the missing keys and the keys found.
        """
        missing = [key for key in DATASET_KEYS if key not in data]
        if missing:
            raise ValueError(f"Missing dataset key(s) {missing}; keys found: {sorted(data)}")
        return cls(
            **{key: data[key] for key in DATASET_KEYS},
            metadata=dict(metadata or {}),
            observation_space=observation_space,
            action_space=action_space,
        )

    def subset(self, indices: np.ndarray | slice | list) -> "OfflineDataset":
        """
        The rows selected by ``indices`` (integer indices, a boolean mask or a slice), as a new dataset.

        Flags are copied as they are: a selection that cuts an episode does not mark the cut, since each
        row stays a valid transition on its own.
        """
        return OfflineDataset(
            **{key: getattr(self, key)[indices] for key in DATASET_KEYS},
            metadata=dict(self.metadata),
            observation_space=self.observation_space,
            action_space=self.action_space,
        )

    def concatenate(self, *others: "OfflineDataset", metadata: Mapping[str, Any] | None = None) -> "OfflineDataset":
        """
        This dataset followed by ``others`` (also callable as ``OfflineDataset.concatenate(a, b, ...)``).

        The last row of every part ends an episode (a timeout unless it is a terminal), so no episode
        runs from one part into the next.

        :param metadata: metadata of the result; by default ``{"parts": [metadata of each part]}``.
        :raises ValueError: if the parts' observation or action sizes differ.
        """
        parts = (self, *others)
        for part in others:
            if (part.obs_dim, part.action_dim) != (self.obs_dim, self.action_dim):
                raise ValueError(
                    f"Cannot concatenate datasets with obs_dim/action_dim {self.obs_dim}/{self.action_dim} and "
                    f"{part.obs_dim}/{part.action_dim}"
                )
        arrays = {key: np.concatenate([getattr(part, key) for part in parts]) for key in DATASET_KEYS}
        part_ends = np.cumsum([len(part) for part in parts]) - 1
        arrays["timeouts"][part_ends] |= ~arrays["terminals"][part_ends]
        return OfflineDataset(
            **arrays,
            metadata=dict(metadata) if metadata is not None else {"parts": [part.metadata for part in parts]},
            observation_space=self.observation_space,
            action_space=self.action_space,
        )

    def content_hash(self) -> str:
        """SHA-256 of the transition arrays (not the metadata): equal exactly when the data is."""
        digest = hashlib.sha256()
        for key in DATASET_KEYS:
            array = np.ascontiguousarray(getattr(self, key))
            digest.update(f"{key}:{array.dtype}:{array.shape};".encode())
            digest.update(array.tobytes())
        return digest.hexdigest()

    def save(self, path: str | os.PathLike) -> Path:
        """
        Write the dataset as a compressed ``.npz`` atomically: one array per D4RL key and ``metadata``, a JSON string.

        The path is used as given (no ``.npz`` is appended); :meth:`load` and ``load_dataset`` read it back
        with identical arrays and metadata.

        :return: the path written.
        """
        final = Path(path)
        with atomic_path(final) as tmp, open(tmp, "wb") as file:
            arrays: dict[str, Any] = {**self.to_dict(), "metadata": np.array(json.dumps(self.metadata))}
            np.savez_compressed(file, **arrays)
            file.flush()
            os.fsync(file.fileno())
        return final

    @classmethod
    def load(cls, path: str | os.PathLike) -> "OfflineDataset":
        """
        Read a dataset written by :meth:`save` (or any ``.npz`` with the six D4RL keys; ``metadata`` is optional).

        :raises FileNotFoundError: if the file does not exist.
        :raises ValueError: naming the file, for a file that is not an ``.npz`` or lacks keys (the keys found are listed).
        """
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as archive:
                arrays = {key: archive[key] for key in archive.files}
        except FileNotFoundError:
            raise
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
            raise ValueError(f"{path}: not a readable .npz dataset ({type(error).__name__}: {error})") from error
        metadata: dict[str, Any] = {}
        if "metadata" in arrays:
            try:
                metadata = json.loads(str(arrays.pop("metadata")))
            except json.JSONDecodeError as error:
                raise ValueError(f"{path}: 'metadata' is not a JSON string ({error})") from error
        try:
            return cls.from_dict(arrays, metadata=metadata)
        except ValueError as error:
            raise ValueError(f"{path}: {error}") from error
