"""Baselines built from the same parts as HiP3: MBPO, MOPO (+ MBPO fine-tuning) and the linear-scalarization pool."""

from sb3_hip3.baselines.ls_pool import LinearScalarizationPool
from sb3_hip3.baselines.mbpo import MBPO
from sb3_hip3.baselines.mopo import MOPO, MOPO_CONFIGS

__all__ = ["MBPO", "MOPO", "MOPO_CONFIGS", "LinearScalarizationPool"]
