"""A one-step task whose optimism-pessimism trade-off is known in closed form: MOSAIC's unit test and demo."""

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class OneStepTradeoffEnv(gym.Env):
    """
    One step per episode: action ``a`` in [-1, 1] earns reward ``a + reward_offset`` and reports
    ``info["uncertainty"] = uncertainty_slope (a + 1)``.

    Every a is Pareto-optimal: optimism wants a = 1 and pessimism a = -1. With reward bounds
    ``(offset - 1, offset + 1)``, utility bounds (0, 1) and horizon 1, MOSAIC's normalized objectives of a
    deterministic action are ``J = ((a + 1) / 2, exp(-slope (a + 1) / kappa))``, so the policy a reference vector
    produces can be checked against the closed form; the offset checks that the steering does not depend on the
    rewards' sign.

    :param reward_offset: added to every reward.
    :param uncertainty_slope: growth of the uncertainty with the action.
    """

    observation_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, reward_offset: float = 0.0, uncertainty_slope: float = 1.5) -> None:
        self.reward_offset = float(reward_offset)
        self.uncertainty_slope = float(uncertainty_slope)

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = float(np.clip(action[0], -1.0, 1.0))
        info = {"uncertainty": self.uncertainty_slope * (a + 1.0)}
        return np.zeros(1, dtype=np.float32), a + self.reward_offset, True, False, info
