"""VecEnv wrappers that let a model trained in one env act in another that differs only in representation."""

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn


class VecCastObservation(VecEnvWrapper):
    """
    Casts a VecEnv's observations to ``observation_space``'s dtype (e.g. a real MuJoCo env's float64 to the float32 a
    model env produced), terminal observations included, and reports that space.

    :param venv: the env to wrap; its observation space must be a Box of the same shape and bounds.
    :param observation_space: the Box whose dtype the observations take.
    """

    def __init__(self, venv: VecEnv, observation_space: spaces.Box) -> None:
        if not same_box_but_dtype(venv.observation_space, observation_space):
            raise ValueError(f"Only the dtype may differ: {venv.observation_space} vs {observation_space}")
        super().__init__(venv, observation_space=observation_space)
        self.dtype = observation_space.dtype

    def reset(self) -> VecEnvObs:
        return np.asarray(self.venv.reset()).astype(self.dtype)

    def step_wait(self) -> VecEnvStepReturn:
        observations, rewards, dones, infos = self.venv.step_wait()
        for info in infos:
            if "terminal_observation" in info:
                info["terminal_observation"] = np.asarray(info["terminal_observation"]).astype(self.dtype)
        return np.asarray(observations).astype(self.dtype), rewards, dones, infos


def same_box_but_dtype(space: spaces.Space, other: spaces.Space) -> bool:
    """Whether two Boxes have the same shape and bounds (as float64) and differ at most in dtype."""
    return (
        isinstance(space, spaces.Box)
        and isinstance(other, spaces.Box)
        and space.shape == other.shape
        and np.array_equal(space.low.astype(np.float64), other.low.astype(np.float64))
        and np.array_equal(space.high.astype(np.float64), other.high.astype(np.float64))
    )
