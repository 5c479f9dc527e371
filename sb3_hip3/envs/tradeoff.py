"""A one-step task whose optimism-pessimism trade-off is known in closed form: MOSAIC's unit test and demo."""

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class OneStepTradeoffEnv(gym.Env):
    """
    One step per episode: action ``a`` in [-1, 1] earns reward ``a`` and reports ``info["uncertainty"] = 1.5 (a + 1)``.

    With gamma = 0 and reward bounds (-1, 1), MOSAIC's normalized objectives of a deterministic action are
    ``J = ((a + 1) / 2, exp(-(a + 1) / kappa * 1.5))`` (``exp(-(a + 1))`` for kappa = 1.5): every a is
    Pareto-optimal, optimism wants a = 1 and pessimism a = -1, so the policy a reference vector produces can be
    checked against the closed form.
    """

    observation_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = float(np.clip(action[0], -1.0, 1.0))
        return np.zeros(1, dtype=np.float32), a, True, False, {"uncertainty": 1.5 * (a + 1.0)}
