"""
The Pareto policy pool: policies with their objective values and provenance, saved as one zip of SB3 zips.

On disk a pool is a zip holding ``manifest.json`` and one SB3 model zip per policy (``policies/<name>.zip``). A
256x256 MOSAIC snapshot (actor, both critic pairs and their targets, three Adam states) is about 5 MB, so the paper's
pool of 100 offline policies takes about 0.5 GB; the ``smoke`` preset's 32x32 policies take about 0.1 MB each.
"""

import io
import json
import os
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_hip3.common.io import atomic_path
from sb3_hip3.common.pareto import cardinality, expected_utility, hypervolume_2d, non_dominated_mask, top_k
from sb3_hip3.mosaic import MOSAIC

MANIFEST = "manifest.json"
FORMAT = "sb3_hip3.ParetoPool/1"


@dataclass
class PoolEntry:
    """
    One policy of the pool.

    :param name: unique name, also its file name inside the pool zip.
    :param objectives: ``(J_r, J_u)`` measured by model rollouts, shape (2,).
    :param reference_vector: the reference vector it was trained toward, shape (2,).
    :param step: the MOSAIC gradient-step count at the snapshot.
    :param model_bytes: the SB3 zip of the model, as bytes (policies are loaded lazily from them).
    :param info: extra provenance (e.g. the phase of the neighbourhood search).
    """

    name: str
    objectives: np.ndarray
    reference_vector: np.ndarray
    step: int
    model_bytes: bytes
    info: dict[str, Any] = field(default_factory=dict)
    _model: BaseAlgorithm | None = field(default=None, repr=False, compare=False)

    def load_model(self, device: th.device | str = "auto", algorithm: type[BaseAlgorithm] = MOSAIC) -> BaseAlgorithm:
        """The entry's SB3 model, loaded from its zip on first use and cached."""
        if self._model is None:
            self._model = algorithm.load(io.BytesIO(self.model_bytes), device=device)
        return self._model

    def manifest(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "objectives": [float(x) for x in self.objectives],
            "reference_vector": [float(x) for x in self.reference_vector],
            "step": int(self.step),
            "info": self.info,
        }


class ParetoPool:
    """
    An ordered collection of :class:`PoolEntry`, with non-dominated sorting on their ``(J_r, J_u)`` (maximised).

    :param entries: initial entries.
    """

    def __init__(self, entries: Sequence[PoolEntry] = ()) -> None:
        self.entries: list[PoolEntry] = []
        for entry in entries:
            self.add_entry(entry)

    def __len__(self) -> int:
        return len(self.entries)

    def __iter__(self) -> Iterator[PoolEntry]:
        return iter(self.entries)

    def __getitem__(self, index: int) -> PoolEntry:
        return self.entries[index]

    @property
    def names(self) -> list[str]:
        return [entry.name for entry in self.entries]

    def add_entry(self, entry: PoolEntry) -> None:
        if entry.name in self.names:
            raise ValueError(f"The pool already holds a policy named {entry.name!r}")
        objectives = np.asarray(entry.objectives, dtype=np.float64)
        if objectives.shape != (2,) or not np.isfinite(objectives).all():
            raise ValueError(f"Pool entry {entry.name!r} needs two finite objectives, got {entry.objectives!r}")
        entry.objectives = objectives
        entry.reference_vector = np.asarray(entry.reference_vector, dtype=np.float64)
        self.entries.append(entry)

    def add(
        self,
        model: BaseAlgorithm,
        objectives: Sequence[float],
        reference_vector: Sequence[float],
        step: int,
        name: str | None = None,
        info: dict[str, Any] | None = None,
    ) -> PoolEntry:
        """Snapshot ``model`` (its SB3 zip, taken now) into the pool and return the new entry."""
        buffer = io.BytesIO()
        model.save(buffer)
        entry = PoolEntry(
            name=name or f"policy-{len(self.entries)}",
            objectives=np.asarray(objectives, dtype=np.float64),
            reference_vector=np.asarray(reference_vector, dtype=np.float64),
            step=int(step),
            model_bytes=buffer.getvalue(),
            info=dict(info or {}),
        )
        self.add_entry(entry)
        return entry

    @property
    def objectives(self) -> np.ndarray:
        """``(J_r, J_u)`` of every entry, shape (n, 2)."""
        return np.array([entry.objectives for entry in self.entries]).reshape(-1, 2)

    def non_dominated(self) -> list[int]:
        """Indices of the entries no other entry dominates (ties: identical objectives are all kept)."""
        return np.flatnonzero(non_dominated_mask(self.objectives)).tolist()

    def metrics(
        self, reference_point: Sequence[float] | None = None, objectives: np.ndarray | None = None
    ) -> dict[str, float]:
        """
        MORL-Baselines' pool metrics: ``hypervolume`` (2-D, above ``reference_point``), ``eum`` (expected utility over
        100 evenly spaced weights) and ``cardinality`` (non-dominated policies).

        :param reference_point: lower-left corner of the hypervolume; default: the nadir of the measured points (the
            per-objective minimum), so the hypervolume measures how far the pool spreads beyond its own worst values.
        :param objectives: (n, 2) points to measure instead of ``self.objectives`` (e.g. normalized ones), in entry order.
        """
        objectives = self.objectives if objectives is None else np.asarray(objectives, dtype=np.float64)
        reference = objectives.min(axis=0) if reference_point is None else np.asarray(reference_point, dtype=np.float64)
        return {
            "hypervolume": hypervolume_2d(objectives, reference),
            "eum": expected_utility(objectives),
            "cardinality": float(cardinality(objectives)),
        }

    def top_k(self, k: int) -> "ParetoPool":
        """
        The best ``k`` entries by non-dominated sorting (front rank, then crowding distance), as a new pool.

        :raises ValueError: if ``k`` is not in [1, len(pool)].
        """
        if not 1 <= k <= len(self):
            raise ValueError(f"Cannot select the top {k} policies from a pool of {len(self)}")
        return ParetoPool([self.entries[i] for i in top_k(self.objectives, k)])

    def save(self, path: str | os.PathLike) -> None:
        """Write the pool as one zip (manifest + one SB3 zip per policy), atomically."""
        with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as archive:
            manifest = {"format": FORMAT, "policies": [entry.manifest() for entry in self.entries]}
            archive.writestr(MANIFEST, json.dumps(manifest, indent=2))
            for entry in self.entries:
                # SB3 zips are already deflated: storing them again compressed gains nothing.
                archive.writestr(f"policies/{entry.name}.zip", entry.model_bytes)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "ParetoPool":
        """
        Read a pool written by :meth:`save`. Policies are loaded lazily (:meth:`PoolEntry.load_model`).

        :raises ValueError: if the file is not a pool zip or is corrupted (a missing or unreadable member).
        """
        path = os.fspath(path)
        if not os.path.exists(path):
            raise FileNotFoundError(f"No pool file at {path}")
        try:
            with zipfile.ZipFile(path) as archive:
                manifest = json.loads(archive.read(MANIFEST))
                if manifest.get("format") != FORMAT:
                    raise ValueError(f"unknown format {manifest.get('format')!r}")
                entries = [
                    PoolEntry(
                        name=item["name"],
                        objectives=np.asarray(item["objectives"]),
                        reference_vector=np.asarray(item["reference_vector"]),
                        step=int(item["step"]),
                        model_bytes=archive.read(f"policies/{item['name']}.zip"),
                        info=item.get("info", {}),
                    )
                    for item in manifest["policies"]
                ]
                bad_member = archive.testzip()
                if bad_member is not None:
                    raise ValueError(f"member {bad_member} fails its CRC check")
        except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, ValueError) as error:
            raise ValueError(f"{path} is not a readable ParetoPool zip: {error}") from error
        return cls(entries)
