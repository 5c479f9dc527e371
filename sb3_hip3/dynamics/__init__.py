"""
The learned world model: the ensemble, the termination functions, the model as an SB3 VecEnv and as a registered
gymnasium env (``sb3_hip3/ModelEnv-v0``, registered on import).
"""

from sb3_hip3.dynamics.ensemble import ProbabilisticEnsemble
from sb3_hip3.dynamics.model_env import ModelEnvVecEnv, step_model_envs
from sb3_hip3.dynamics.model_gym_env import MODEL_ENV_ID, ModelGymEnv, register_model_env
from sb3_hip3.dynamics.termination import get_termination_fn

__all__ = [
    "MODEL_ENV_ID",
    "ModelEnvVecEnv",
    "ModelGymEnv",
    "ProbabilisticEnsemble",
    "get_termination_fn",
    "register_model_env",
    "step_model_envs",
]
