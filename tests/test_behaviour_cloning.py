import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC

from sb3_hip3.common.behaviour_cloning import behaviour_clone


def _sac(seed=0):
    env = gym.make("Pendulum-v1")
    env.observation_space = spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32)
    env.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    return SAC("MlpPolicy", env, policy_kwargs={"net_arch": [64, 64]}, seed=seed, device="cpu")


def _deterministic_actions(model, observations):
    with th.no_grad():
        mean, _, _ = model.actor.get_action_dist_params(th.as_tensor(observations))
    return th.tanh(mean).numpy()


def test_behaviour_cloning_recovers_a_known_state_to_action_map():
    rng = np.random.default_rng(0)
    observations = rng.normal(size=(2000, 3)).astype(np.float32)
    # Saturated in places, as D4RL data is: the mean, not a wide squashed Gaussian, must fit them.
    actions = np.clip(1.5 * np.tanh(observations[:, :2] - 0.5 * observations[:, 2:]), -1, 1).astype(np.float32)
    model = _sac()
    before = float(((_deterministic_actions(model, observations) - actions) ** 2).mean())
    first, last = behaviour_clone(model.actor, observations, actions, n_steps=1500, batch_size=128, learning_rate=3e-3, seed=0)
    after = float(((_deterministic_actions(model, observations) - actions) ** 2).mean())
    assert before > 0.3 and after < 0.02
    assert last < first / 10
    # The actor's own (RL) optimizer is left as it was.
    assert not model.actor.optimizer.state


def test_behaviour_cloning_is_seeded_and_checks_its_input():
    rng = np.random.default_rng(1)
    observations = rng.normal(size=(200, 3)).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(200, 2)).astype(np.float32)
    results = []
    for _ in range(2):
        model = _sac(seed=3)
        behaviour_clone(model.actor, observations, actions, n_steps=20, seed=5)
        results.append(_deterministic_actions(model, observations))
    np.testing.assert_array_equal(results[0], results[1])
    with pytest.raises(ValueError, match="200 observations but 199 actions"):
        behaviour_clone(_sac().actor, observations, actions[:199], n_steps=5)
    with pytest.raises(ValueError, match="n_steps must be positive"):
        behaviour_clone(_sac().actor, observations, actions, n_steps=0)
