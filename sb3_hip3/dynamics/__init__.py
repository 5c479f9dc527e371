"""The learned world model: the ensemble, the termination functions and the model as an SB3 VecEnv."""

from sb3_hip3.dynamics.ensemble import ProbabilisticEnsemble
from sb3_hip3.dynamics.model_env import ModelEnvVecEnv
from sb3_hip3.dynamics.termination import get_termination_fn

__all__ = ["ModelEnvVecEnv", "ProbabilisticEnsemble", "get_termination_fn"]
