"""MOSAIC: SAC with two objectives, the constraint/correction stage and MGDA ascent (HiP3 Algorithm 2)."""

from sb3_hip3.mosaic.buffers import MultiObjectiveReplayBuffer
from sb3_hip3.mosaic.mosaic import MOSAIC
from sb3_hip3.mosaic.policies import MlpPolicy, MOSAICPolicy

__all__ = ["MOSAIC", "MOSAICPolicy", "MlpPolicy", "MultiObjectiveReplayBuffer"]
