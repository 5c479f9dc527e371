"""A replay buffer that stores MOSAIC's second objective next to SB3's scalar reward."""

from typing import Any, NamedTuple, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env import VecNormalize


class MultiObjectiveReplayBufferSamples(NamedTuple):
    """SB3's ``ReplayBufferSamples`` plus the world model's uncertainty of each transition, shape (batch, 1)."""

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    uncertainties: th.Tensor
    discounts: th.Tensor | None = None


class MultiObjectiveReplayBuffer(ReplayBuffer):
    """
    ``ReplayBuffer`` that also keeps ``info[uncertainty_key]`` of every transition.

    SB3's ``rewards`` stay the env reward r_hat, so every wrapper and logger keeps working; the uncertainty u is
    stored raw (not as exp(-u / kappa)) so that kappa remains a property of the learner, not of the data. The buffer
    also tracks the smallest and largest reward and the smallest uncertainty it has seen (:meth:`signal_ranges`), the
    bounds of what any policy can earn on its transitions.

    :param uncertainty_key: the info key that carries the uncertainty (``ModelEnvVecEnv`` writes ``"uncertainty"``).
    Other parameters are ``ReplayBuffer``'s; ``optimize_memory_usage`` is not supported.
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        uncertainty_key: str = "uncertainty",
    ) -> None:
        if optimize_memory_usage:
            raise ValueError("MultiObjectiveReplayBuffer does not support optimize_memory_usage=True")
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=False,
            handle_timeout_termination=handle_timeout_termination,
        )
        self.uncertainty_key = uncertainty_key
        self.uncertainties = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        self.reward_min = np.inf
        self.reward_max = -np.inf
        self.uncertainty_min = np.inf

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        try:
            uncertainty = [info[self.uncertainty_key] for info in infos]
        except KeyError:
            raise KeyError(
                f"The env's info has no {self.uncertainty_key!r} key: MOSAIC needs a VecEnv whose infos carry the "
                f"uncertainty of each step (ModelEnvVecEnv does), or set uncertainty_key to the key your env uses"
            ) from None
        self.uncertainties[self.pos] = np.asarray(uncertainty, dtype=np.float32)
        self.reward_min = min(self.reward_min, float(np.min(reward)))
        self.reward_max = max(self.reward_max, float(np.max(reward)))
        self.uncertainty_min = min(self.uncertainty_min, float(np.min(self.uncertainties[self.pos])))
        super().add(obs, next_obs, action, reward, done, infos)

    def signal_ranges(self, env: VecNormalize | None = None) -> tuple[float, float, float]:
        """
        ``(reward_min, reward_max, uncertainty_min)`` over every transition added so far (also those since
        overwritten), the rewards on the scale :meth:`sample` returns them with ``env``.

        :raises ValueError: if nothing has been added yet.
        """
        if not np.isfinite(self.uncertainty_min):
            raise ValueError("The replay buffer is empty: it has no reward or uncertainty range yet")
        low, high = self._normalize_reward(np.array([self.reward_min, self.reward_max], dtype=np.float32), env)
        return float(low), float(high), self.uncertainty_min

    def _get_samples(  # type: ignore[override]
        self, batch_inds: np.ndarray, env: VecNormalize | None = None
    ) -> MultiObjectiveReplayBufferSamples:
        # SB3 draws the sub-env of each sample inside _get_samples; draw it here so that the uncertainty
        # comes from the same (row, sub-env) cell as the rest of the transition.
        env_indices = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))
        data = (
            # Arrays in, arrays out (SB3 types _normalize_obs for dict observations too).
            cast(np.ndarray, self._normalize_obs(self.observations[batch_inds, env_indices, :], env)),
            self.actions[batch_inds, env_indices, :],
            cast(np.ndarray, self._normalize_obs(self.next_observations[batch_inds, env_indices, :], env)),
            (self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])).reshape(-1, 1),
            self._normalize_reward(self.rewards[batch_inds, env_indices].reshape(-1, 1), env),
            self.uncertainties[batch_inds, env_indices].reshape(-1, 1),
        )
        return MultiObjectiveReplayBufferSamples(*tuple(map(self.to_torch, data)))
