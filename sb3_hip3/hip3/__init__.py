"""HiP3 (Algorithm 1): the Pareto policy pool built offline and the bandit-driven fine-tuning online."""

from sb3_hip3.hip3.finetune import HierarchicalSAC
from sb3_hip3.hip3.hip3 import HiP3
from sb3_hip3.hip3.pool import ParetoPool, PoolEntry

__all__ = ["HiP3", "HierarchicalSAC", "ParetoPool", "PoolEntry"]
