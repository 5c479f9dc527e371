"""Offline datasets: the :class:`OfflineDataset` container, loaders for our ``.npz``, D4RL and Minari, and D4RL's recipe."""

from sb3_hip3.data.dataset import DATASET_KEYS, OfflineDataset
from sb3_hip3.data.generate import DATASET_KINDS, EXPERT_TARGET_SCORES, MEDIUM_TARGET_SCORES, make_dataset
from sb3_hip3.data.loaders import from_d4rl, from_minari, load_dataset

__all__ = [
    "DATASET_KEYS",
    "DATASET_KINDS",
    "EXPERT_TARGET_SCORES",
    "MEDIUM_TARGET_SCORES",
    "OfflineDataset",
    "from_d4rl",
    "from_minari",
    "load_dataset",
    "make_dataset",
]
