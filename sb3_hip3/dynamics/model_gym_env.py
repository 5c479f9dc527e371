"""
The learned world model as a single gymnasium env, registered as ``sb3_hip3/ModelEnv-v0``.

It is the one-env face of :class:`~sb3_hip3.dynamics.model_env.ModelEnvVecEnv`, for tools that build their own VecEnv
from a gymnasium id, such as rl-zoo3 (``zoo_configs/train.py``)::

    env = gym.make("sb3_hip3/ModelEnv-v0", ensemble_path="ensemble.pt", dataset_path="hopper-random.npz",
                   env_id="Hopper-v4", horizon=5)

Importing this module registers the id, so ``gym.make("sb3_hip3.dynamics.model_gym_env:sb3_hip3/ModelEnv-v0", ...)``
also works in a process that has not imported ``sb3_hip3`` (e.g. a ``SubprocVecEnv`` worker).
Code that holds an ensemble in memory should use ``ModelEnvVecEnv`` itself: it steps all rollouts in one batched
forward pass, where a VecEnv of these envs makes one pass per env.
"""

import functools
import os
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import torch as th

from sb3_hip3.data.loaders import load_dataset
from sb3_hip3.dynamics.ensemble import ProbabilisticEnsemble
from sb3_hip3.dynamics.model_env import ModelEnvVecEnv

MODEL_ENV_ID = "sb3_hip3/ModelEnv-v0"


# rl-zoo3 builds n_envs copies of the env (n_envs = the rollout batch size, 50 in Table 6): sharing one loaded
# ensemble and one start-state array among them keeps memory at one copy. Sharing is safe because every
# ModelEnvVecEnv draws its noise from its own generator and nothing here trains the ensemble. The file's
# modification time is part of the key, so a rewritten file is read again.
@functools.lru_cache(maxsize=4)
def _cached_ensemble(path: str, mtime_ns: int, device: str) -> ProbabilisticEnsemble:
    return ProbabilisticEnsemble.load(path, device=device)


@functools.lru_cache(maxsize=4)
def _cached_start_states(path: str, mtime_ns: int) -> np.ndarray:
    states = load_dataset(path).observations
    states.flags.writeable = False
    return states


class ModelGymEnv(gym.Env[np.ndarray, np.ndarray]):
    """
    One model rollout at a time through a saved :class:`ProbabilisticEnsemble`, as a gymnasium env.

    Each episode starts from an observation of the dataset drawn uniformly, steps through a random elite, ends by the
    env family's termination function (``terminated``) or after ``horizon`` steps (``truncated``), and every step's
    info carries ``info["uncertainty"]``, the ensemble's ``u(s, a)`` that MOSAIC's second objective is made of.
    A diverged prediction ends the episode as terminated with reward 0 (see ``ModelEnvVecEnv``).

    :param ensemble_path: file written by ``ProbabilisticEnsemble.save``.
    :param dataset_path: dataset (our ``.npz``, a D4RL hdf5 file or a local Minari dataset) whose observations are the
        start states; read by :func:`sb3_hip3.data.load_dataset`.
    :param env_id: gymnasium id (or env family) of the modelled env, for its termination function; ``None`` ends
        episodes only by ``horizon``.
    :param horizon: rollout length k.
    :param seed: seed of start states, elite choice and model noise (``reset(seed=...)`` re-seeds).
    :param device: device of the ensemble.
    """

    def __init__(
        self,
        ensemble_path: str | os.PathLike,
        dataset_path: str | os.PathLike,
        env_id: str | None = None,
        horizon: int = 1,
        seed: int | None = None,
        device: th.device | str = "auto",
    ) -> None:
        ensemble_file, dataset_file = os.path.abspath(ensemble_path), os.path.abspath(dataset_path)
        ensemble = _cached_ensemble(ensemble_file, os.stat(ensemble_file).st_mtime_ns, str(device))
        start_states = _cached_start_states(dataset_file, os.stat(dataset_file).st_mtime_ns)
        self.model_env = ModelEnvVecEnv(ensemble, start_states, env_id=env_id, horizon=horizon, n_envs=1, seed=seed)
        self.observation_space = self.model_env.observation_space
        self.action_space = self.model_env.action_space

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self.model_env.seed(seed)
        return np.asarray(self.model_env.reset())[0], {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, rewards, dones, infos = self.model_env.step(np.asarray(action)[None])
        info = dict(infos[0])
        if not dones[0]:
            return np.asarray(obs)[0], float(rewards[0]), False, False, info
        # The VecEnv has already started its next rollout; a gymnasium env returns the last state and waits for reset().
        last_obs = info.pop("terminal_observation")
        truncated = bool(info.pop("TimeLimit.truncated"))
        return last_obs, float(rewards[0]), not truncated, truncated, info


def register_model_env() -> None:
    """Register ``sb3_hip3/ModelEnv-v0`` with gymnasium (a no-op when it is registered already)."""
    if MODEL_ENV_ID not in gym.registry:
        gym.register(id=MODEL_ENV_ID, entry_point=f"{__name__}:ModelGymEnv")


register_model_env()
