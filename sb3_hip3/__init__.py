"""sb3_hip3: HiP3 (Hierarchical Pareto Policy Pool) and MOSAIC for Stable-Baselines3."""

import os

from sb3_hip3.common.bandits import LinUCB
from sb3_hip3.common.scores import normalized_score
from sb3_hip3.data import OfflineDataset, load_dataset, make_dataset
from sb3_hip3.dynamics import ModelEnvVecEnv, ProbabilisticEnsemble, get_termination_fn
from sb3_hip3.envs import novel_env_id, register_novel_envs
from sb3_hip3.hip3 import HiP3, ParetoPool
from sb3_hip3.mosaic import MOSAIC

# Read version from file
version_file = os.path.join(os.path.dirname(__file__), "version.txt")
with open(version_file) as file_handler:
    __version__ = file_handler.read().strip()

__all__ = [
    "MOSAIC",
    "HiP3",
    "LinUCB",
    "ModelEnvVecEnv",
    "OfflineDataset",
    "ParetoPool",
    "ProbabilisticEnsemble",
    "get_termination_fn",
    "load_dataset",
    "make_dataset",
    "normalized_score",
    "novel_env_id",
    "register_novel_envs",
]
