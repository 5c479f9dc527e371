"""
What the benchmark scripts that read a run's HiP3 pools share: the arguments naming a cell of a results root, the
offline folder and pool of one seed there, a recorded reference-vector job to train again, the states a policy
visits, and the head of the markdown they write.
"""

import argparse
import json
import os
import shlex
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_hip3.benchmark import FAMILY_ENV_IDS, Job, Layout
from sb3_hip3.envs import novel_env_id
from sb3_hip3.hip3 import HiP3, ParetoPool, PoolEntry
from sb3_hip3.hip3.offline import ReferenceVectorJob


@dataclass(frozen=True)
class Cell:
    """
    One benchmark cell of a results root: its env, its dataset kind, the root's layout and, in an ablation's root,
    the HiP3 preset overrides of the variant whose pools it reads (none: the preset's own).
    """

    env_id: str
    kind: str
    layout: Layout
    overrides: tuple[tuple[str, object], ...] = ()

    def offline_dir(self, seed: int, overrides: tuple[tuple[str, object], ...] | None = None) -> str:
        """The HiP3 offline artifacts of ``seed`` (of an ablation variant, given its ``overrides``; default the cell's)."""
        overrides = self.overrides if overrides is None else overrides
        return self.layout.offline_dir(Job("offline", "hip3", self.env_id, self.kind, seed, overrides=overrides))

    def pool(self, seed: int) -> ParetoPool:
        """The HiP3 pool of ``seed``."""
        return ParetoPool.load(os.path.join(self.offline_dir(seed), "pool.zip"))

    def policies(self, seed: int) -> Iterator[tuple[PoolEntry, BaseAlgorithm]]:
        """Each policy of ``seed``'s pool with its model, loaded on the CPU as the pool's algorithm."""
        for entry in self.pool(seed):
            yield entry, entry.load_model("cpu", HiP3.pool_algorithm)

    def task_env_id(self, task: str) -> str:
        """The env of ``task``: ``same`` is the cell's env, ``novel`` its novel variant."""
        return self.env_id if task == "same" else novel_env_id(self.env_id)


def add_cell_arguments(parser: argparse.ArgumentParser) -> None:
    """``--results``, ``--preset``, ``--cell``, ``--seeds`` and ``--out``."""
    parser.add_argument("--results", required=True, help="a benchmark results root holding the cell's artifacts")
    parser.add_argument("--preset", default="mini")
    parser.add_argument("--cell", default="hopper-random")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--out", required=True, help="markdown file to write")


def parse_cell(args: argparse.Namespace, root: str | None = None) -> Cell:
    """The cell ``args`` name, in the results folder ``root`` (default: the preset's own)."""
    family, kind = args.cell.split("-", 1)
    return Cell(FAMILY_ENV_IDS[family], kind, Layout(os.path.join(args.results, root or args.preset), None, args.preset))


def recorded_job(job_path: str, job_dir: str, mosaic_overrides: dict[str, Any]) -> tuple[ReferenceVectorJob, dict[str, Any]]:
    """
    The reference-vector job recorded in ``job_path`` (its ``job.json``: the run's model, start states, seed and
    budget) with ``mosaic_overrides`` on its MOSAIC settings, to be trained again in ``job_dir`` on the CPU; and the
    recorded description (with the overrides).
    """
    with open(os.path.join(job_path, "job.json")) as file:
        spec = json.load(file)
    spec["mosaic_kwargs"].update(mosaic_overrides)
    run_dir = os.path.dirname(os.path.dirname(os.path.abspath(job_path)))
    fields = {key: tuple(value) if isinstance(value, list) else value for key, value in spec.items()}
    job = ReferenceVectorJob(
        job_dir=job_dir,
        ensemble_path=os.path.join(run_dir, "model", "ensemble.pt"),
        start_states_path=os.path.join(run_dir, "model", "start_states.npy"),
        device="cpu",
        **fields,
    )
    return job, spec


def episode_states(model: BaseAlgorithm, env_id: str, seeds: Sequence[int], deterministic: bool) -> np.ndarray:
    """The observations of one episode of ``model`` on ``env_id`` per reset seed, in order, (n, obs_dim)."""
    env = gym.make(env_id)
    states = []
    for seed in seeds:
        observation, _ = env.reset(seed=seed)
        done = False
        while not done:
            states.append(observation)
            action, _ = model.predict(observation, deterministic=deterministic)
            observation, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
    env.close()
    return np.asarray(states)


def markdown_head(title: str, doc: str) -> list[str]:
    """A title, the script's docstring without its usage example (its last three lines) and the command as run."""
    return [f"# {title}", "", *doc.strip().splitlines()[:-3], f"`{shlex.join(['python', *sys.argv])}`"]
