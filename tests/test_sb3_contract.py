"""
SB3's model-list contract (its tests/test_save_load.py and test_utils.py, as sb3-contrib runs them over its own
algorithms) over MOSAIC, MBPO and MOPO: save / load equality, set_parameters(exact_match), replay-buffer save / load,
load then learn, set_env, deterministic predict.
"""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_hip3.baselines import MBPO, MOPO
from sb3_hip3.dynamics import ModelEnvVecEnv, ProbabilisticEnsemble
from sb3_hip3.mosaic import MOSAIC

ALGORITHMS = ("mosaic", "mbpo", "mopo")


class DriftEnv(gym.Env):
    """x' = x + 0.1 a, reward -|x'|, 20 steps, 2-D observations (x, t / 20)."""

    observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = float(self.np_random.uniform(-1, 1)), 0
        return self._obs(), {}

    def _obs(self):
        return np.array([self.x, self.t / 20], dtype=np.float32)

    def step(self, action):
        a = float(np.clip(action[0], -1, 1))
        self.x += 0.1 * a
        self.t += 1
        return self._obs(), -abs(self.x), False, self.t >= 20, {}


class UncertaintyInfo(gym.Wrapper):
    """Adds ``info["uncertainty"] = |a|`` to any env, what MOSAIC reads from a model env."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "uncertainty": float(np.abs(action).sum())}


class OtherSpacesEnv(DriftEnv):
    observation_space = spaces.Box(-np.inf, np.inf, (3,), np.float32)


def never_terminates(obs, actions, next_obs):
    return np.zeros(len(obs), dtype=bool)


@pytest.fixture(scope="module")
def drift_ensemble():
    env, rng = DriftEnv(), np.random.default_rng(0)
    rows = {key: [] for key in ("observations", "actions", "rewards", "next_observations")}
    obs, _ = env.reset(seed=0)
    for _ in range(400):
        action = rng.uniform(-1, 1, 1).astype(np.float32)
        next_obs, reward, _, truncated, _ = env.step(action)
        for key, value in zip(rows, (obs, action, reward, next_obs)):
            rows[key].append(value)
        obs = env.reset()[0] if truncated else next_obs
    data = {key: np.asarray(value, dtype=np.float32) for key, value in rows.items()}
    ensemble = ProbabilisticEnsemble(env.observation_space, env.action_space, n_models=2, n_elites=2, hidden_sizes=(16,))
    ensemble.fit(data, max_epochs=3)
    return ensemble, data["observations"]


def make_env(name, drift_ensemble):
    if name == "mopo":
        ensemble, states = drift_ensemble
        return ModelEnvVecEnv(ensemble, states, termination_fn=never_terminates, horizon=5, n_envs=2, seed=0)
    return DummyVecEnv([lambda: UncertaintyInfo(DriftEnv())])


def make_model(name, drift_ensemble):
    common = {"learning_starts": 20, "batch_size": 16, "policy_kwargs": {"net_arch": [16]}, "seed": 0, "device": "cpu"}
    env = make_env(name, drift_ensemble)
    if name == "mosaic":
        return MOSAIC("MlpPolicy", env, **common)
    if name == "mopo":
        return MOPO("MlpPolicy", env, penalty_coef=0.5, **common)
    ensemble_kwargs = {"n_models": 2, "n_elites": 2, "hidden_sizes": (16,)}
    return MBPO(
        "MlpPolicy", env, termination_fn=never_terminates, ensemble_kwargs=ensemble_kwargs, model_train_freq=20,
        rollout_batch_size=20, model_fit_kwargs={"max_epochs": 1}, gradient_steps=1, **common,
    )  # fmt: skip


def load(name, path, env=None):
    algorithm = {"mosaic": MOSAIC, "mbpo": MBPO, "mopo": MOPO}[name]
    kwargs = {"termination_fn": never_terminates} if name == "mbpo" else {}
    return algorithm.load(path, env=env, device="cpu", **kwargs)


@pytest.fixture(params=ALGORITHMS)
def trained(request, drift_ensemble):
    model = make_model(request.param, drift_ensemble)
    model.learn(60)
    return request.param, model


def observations():
    return np.random.default_rng(1).uniform(-1, 1, (8, 2)).astype(np.float32)


def test_save_load_gives_the_same_parameters_and_actions(trained, tmp_path):
    name, model = trained
    model.save(tmp_path / "model.zip")
    loaded = load(name, tmp_path / "model.zip")
    for key, tensor in model.policy.state_dict().items():
        th.testing.assert_close(loaded.policy.state_dict()[key], tensor, msg=key)
    np.testing.assert_array_equal(
        loaded.predict(observations(), deterministic=True)[0], model.predict(observations(), deterministic=True)[0]
    )


def test_deterministic_predict_is_deterministic(trained):
    _, model = trained
    first = model.predict(observations(), deterministic=True)[0]
    np.testing.assert_array_equal(model.predict(observations(), deterministic=True)[0], first)
    assert first.shape == (8, 1) and np.all(np.abs(first) <= 1.0)


def test_set_parameters_exact_match(trained):
    _, model = trained
    params = model.get_parameters()
    # Every object SB3 saves (the policy and each optimizer, MOSAIC's Q_u optimizer and MBPO's ensemble included).
    assert "policy" in params and "actor.optimizer" in params
    partial = {name: value for name, value in params.items() if name != "actor.optimizer"}
    with pytest.raises(ValueError, match=r"actor\.optimizer"):
        model.set_parameters(partial, exact_match=True)
    model.set_parameters(partial, exact_match=False)
    truncated = {**params, "policy": dict(list(params["policy"].items())[1:])}
    with pytest.raises(RuntimeError, match="Missing key"):
        model.set_parameters(truncated, exact_match=True)
    # Round trip: setting the parameters one got changes nothing.
    before = model.predict(observations(), deterministic=True)[0]
    model.set_parameters(params, exact_match=True)
    np.testing.assert_array_equal(model.predict(observations(), deterministic=True)[0], before)


def test_replay_buffer_save_load(trained, tmp_path):
    _, model = trained
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    size, rewards = model.replay_buffer.size(), model.replay_buffer.rewards.copy()
    model.replay_buffer = None
    model.load_replay_buffer(tmp_path / "buffer.pkl")
    assert model.replay_buffer.size() == size
    np.testing.assert_array_equal(model.replay_buffer.rewards, rewards)
    if isinstance(model, MOSAIC):
        assert model.replay_buffer.uncertainties[:size].any()


def test_load_then_learn_and_set_env(trained, tmp_path, drift_ensemble):
    name, model = trained
    model.save(tmp_path / "model.zip")
    loaded = load(name, tmp_path / "model.zip", env=make_env(name, drift_ensemble))
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded.num_timesteps >= model.num_timesteps + 40
    loaded.set_env(make_env(name, drift_ensemble))
    with pytest.raises(ValueError, match="spaces do not match"):
        loaded.set_env(DummyVecEnv([OtherSpacesEnv] * loaded.n_envs))
