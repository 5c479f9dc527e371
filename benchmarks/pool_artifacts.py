"""
What the benchmark scripts that read a run's HiP3 pools share: the arguments naming a cell of a results root, the
offline folder and pool of one seed there, and the head of the markdown they write.
"""

import argparse
import os
import shlex
import sys
from collections.abc import Iterator
from dataclasses import dataclass

from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_hip3.benchmark import FAMILY_ENV_IDS, Job, Layout
from sb3_hip3.envs import novel_env_id
from sb3_hip3.hip3 import HiP3, ParetoPool, PoolEntry


@dataclass(frozen=True)
class Cell:
    """One benchmark cell of a results root: its env, its dataset kind and the root's layout."""

    env_id: str
    kind: str
    layout: Layout

    def offline_dir(self, seed: int, overrides: tuple[tuple[str, object], ...] = ()) -> str:
        """The HiP3 offline artifacts of ``seed`` (of an ablation variant, given its ``overrides``)."""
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


def markdown_head(title: str, doc: str) -> list[str]:
    """A title, the script's docstring without its usage example (its last three lines) and the command as run."""
    return [f"# {title}", "", *doc.strip().splitlines()[:-3], f"`{shlex.join(['python', *sys.argv])}`"]
