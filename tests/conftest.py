"""Shared fixtures: a small synthetic system whose dynamics and reward are known in closed form."""

import numpy as np
import pytest
from gymnasium import spaces

from sb3_hip3.dynamics.ensemble import ProbabilisticEnsemble

OBS_DIM, ACTION_DIM = 3, 2
REWARD_DIRECTION = np.array([1.0, -0.5], dtype=np.float32)


def synthetic_transitions(n: int, seed: int, low: float = -1.0, high: float = 1.0) -> dict[str, np.ndarray]:
    """
    Transitions of ``s' = s + 0.2 tanh(s) + 0.1 B a + noise``, ``r = c . a - 0.1 ||s||^2`` with s ~ U[low, high]^3.

    The reward favours the action direction ``c = REWARD_DIRECTION``, so a policy trained on a model of this
    system must learn to push its actions toward ``c``.
    """
    rng = np.random.default_rng(seed)
    obs = rng.uniform(low, high, size=(n, OBS_DIM)).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(n, ACTION_DIM)).astype(np.float32)
    mixing = np.array([[1.0, 0.0], [0.0, 1.0], [0.5, -0.5]], dtype=np.float32)
    next_obs = obs + 0.2 * np.tanh(obs) + 0.1 * actions @ mixing.T + 0.01 * rng.normal(size=obs.shape).astype(np.float32)
    rewards = actions @ REWARD_DIRECTION - 0.1 * (obs**2).sum(axis=1)
    return {
        "observations": obs,
        "actions": actions,
        "rewards": rewards.astype(np.float32),
        "next_observations": next_obs.astype(np.float32),
    }


def synthetic_spaces() -> tuple[spaces.Box, spaces.Box]:
    return (
        spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32),
        spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32),
    )


def small_ensemble(seed: int = 0, **kwargs) -> ProbabilisticEnsemble:
    observation_space, action_space = synthetic_spaces()
    kwargs = {"n_models": 5, "n_elites": 3, "hidden_sizes": (32, 32), "batch_size": 64, **kwargs}
    return ProbabilisticEnsemble(observation_space, action_space, seed=seed, device="cpu", **kwargs)


@pytest.fixture(scope="session")
def fitted_ensemble() -> ProbabilisticEnsemble:
    ensemble = small_ensemble(seed=0)
    ensemble.fit(synthetic_transitions(2000, seed=0), max_epochs=60)
    return ensemble
