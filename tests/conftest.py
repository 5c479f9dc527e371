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


def hopper_random_transitions(n: int, seed: int) -> dict[str, np.ndarray]:
    """``n`` transitions of Hopper-v4 under uniformly random actions (episodes reset on termination)."""
    import gymnasium as gym

    env = gym.make("Hopper-v4")
    rng = np.random.default_rng(seed)
    rows: dict[str, list] = {key: [] for key in ("observations", "actions", "rewards", "next_observations", "terminals")}
    obs, _ = env.reset(seed=seed)
    for _ in range(n):
        action = rng.uniform(-1, 1, size=3).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for key, value in zip(rows, (obs, action, reward, next_obs, terminated)):
            rows[key].append(value)
        obs = env.reset()[0] if terminated or truncated else next_obs
    data = {key: np.asarray(value, dtype=np.float32) for key, value in rows.items()}
    data["terminals"] = data["terminals"].astype(bool)
    return data


@pytest.fixture(scope="session")
def hopper_data() -> dict[str, np.ndarray]:
    return hopper_random_transitions(3000, seed=0)


@pytest.fixture(scope="session")
def hopper_ensemble(hopper_data) -> ProbabilisticEnsemble:
    import gymnasium as gym

    env = gym.make("Hopper-v4")
    ensemble = ProbabilisticEnsemble(
        env.observation_space, env.action_space, n_models=5, n_elites=3, hidden_sizes=(64, 64), seed=0, device="cpu"
    )
    ensemble.fit(hopper_data, max_epochs=40)
    return ensemble


def as_offline_dataset(data: dict[str, np.ndarray], env_id: str = "Hopper-v4"):
    """An OfflineDataset of transitions made by :func:`hopper_random_transitions` (the last row ends an episode)."""
    from sb3_hip3.data import OfflineDataset

    timeouts = np.zeros(len(data["rewards"]), dtype=bool)
    timeouts[-1] = not data["terminals"][-1]
    return OfflineDataset(
        data["observations"],
        data["actions"],
        data["rewards"],
        data["next_observations"],
        data["terminals"],
        timeouts,
        metadata={"env_id": env_id},
    )


#: A HiP3 small enough to build its pool in seconds: 2 reference vectors, 2 + 2x1 blocks of 20 model steps each.
def make_mosaic(reference_vector=(0.5, 0.5), **kwargs):
    """A MOSAIC on the one-step trade-off task, with the objective scale given (seed 0, 32 x 32, batch 64)."""
    from sb3_hip3.envs.tradeoff import OneStepTradeoffEnv
    from sb3_hip3.mosaic import MOSAIC

    kwargs = {
        "gamma": 0.0,
        "reward_bounds": (-1.0, 1.0),
        "utility_bounds": (0.0, 1.0),
        "horizon": 1.0,
        "learning_starts": 64,
        "batch_size": 64,
        "ent_coef": "auto_0.1",
        "policy_kwargs": {"net_arch": [32, 32]},
        "seed": 0,
        "device": "cpu",
        **kwargs,
    }
    return MOSAIC("MlpPolicy", OneStepTradeoffEnv(), reference_vector=reference_vector, **kwargs)


def model_env_mosaic(ensemble: ProbabilisticEnsemble, **kwargs):
    """A MOSAIC on 5-step rollouts of the synthetic system's model ``ensemble`` (episodes that bootstrap), seed 0."""
    from sb3_hip3.dynamics.model_env import ModelEnvVecEnv
    from sb3_hip3.mosaic import MOSAIC

    start_states = synthetic_transitions(100, seed=3)["observations"]
    env = ModelEnvVecEnv(ensemble, start_states, env_id=None, horizon=5, n_envs=8, seed=0)
    kwargs = {"learning_starts": 40, "batch_size": 32, "policy_kwargs": {"net_arch": [32, 32]}, "seed": 0, **kwargs}
    return MOSAIC("MlpPolicy", env, device="cpu", **kwargs)


TINY_HIP3 = {
    "n_reference_vectors": 2,
    "n_global_blocks": 2,
    "n_local_blocks": 1,
    "block_steps": 20,
    "n_offline_policies": 4,
    "n_online_policies": 2,
    "offline_rollout_batch_size": 10,
    "n_model_eval_rollouts": 5,
    "model_eval_horizon": 10,
    "policy_kwargs": {"net_arch": [32, 32]},
    "mosaic_kwargs": {"learning_starts": 50},
    "ensemble_kwargs": {"n_models": 3, "n_elites": 2, "hidden_sizes": (32, 32)},
    "model_fit_kwargs": {"max_epochs": 5},
    "topk_rollouts": 1,
    "topk_horizon": 20,
    "model_train_freq": 50,
    "online_rollout_batch_size": 200,
    "gradient_steps": 1,
    "batch_size": 64,
    "eval_freq": 100,
    "n_eval_episodes": 2,
    "n_jobs": 1,
    "seed": 0,
    "verbose": 0,
    "device": "cpu",
}
