import numpy as np
import pytest
from conftest import ACTION_DIM, OBS_DIM, REWARD_DIRECTION, synthetic_transitions
from stable_baselines3 import SAC
from stable_baselines3.common.vec_env import VecMonitor

from sb3_hip3.dynamics.ensemble import copy_ensemble
from sb3_hip3.dynamics.model_env import ModelEnvVecEnv, step_model_envs


@pytest.fixture
def start_states():
    return synthetic_transitions(200, seed=11)["observations"]


def random_actions(n_envs: int, rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(-1, 1, size=(n_envs, ACTION_DIM)).astype(np.float32)


def is_start_state(rows: np.ndarray, start_states: np.ndarray) -> np.ndarray:
    return (rows[:, None, :] == start_states[None]).all(axis=2).any(axis=1)


def test_horizon_truncation_auto_reset_and_infos(fitted_ensemble, start_states):
    env = ModelEnvVecEnv(fitted_ensemble, start_states, horizon=3, n_envs=4, seed=0)
    obs = env.reset()
    assert obs.shape == (4, OBS_DIM) and obs.dtype == np.float32
    assert is_start_state(obs, start_states).all()
    rng = np.random.default_rng(0)
    for step in range(1, 10):
        obs, rewards, dones, infos = env.step(random_actions(4, rng))
        assert rewards.shape == (4,) and dones.shape == (4,)
        assert all(info["uncertainty"] > 0 for info in infos)
        if step % 3 == 0:
            assert dones.all()
            assert all(info["TimeLimit.truncated"] for info in infos)
            assert all(info["terminal_observation"].shape == (OBS_DIM,) for info in infos)
            # The returned observation is already the next episode's start state.
            assert is_start_state(obs, start_states).all()
            assert not is_start_state(np.stack([info["terminal_observation"] for info in infos]), start_states).any()
        else:
            assert not dones.any()
            assert not any("terminal_observation" in info for info in infos)


def test_envs_of_one_model_step_together_as_each_steps_alone(fitted_ensemble, start_states):
    """Each env keeps its own elites, noise, horizons and resets; only the network pass is shared."""

    def terminate_if_positive(obs, actions, next_obs):
        return next_obs[:, 0] > 0.5

    def envs():
        return [
            ModelEnvVecEnv(fitted_ensemble, start_states, horizon=2, n_envs=3, seed=0),
            ModelEnvVecEnv(fitted_ensemble, start_states, horizon=5, n_envs=7, seed=1),
            ModelEnvVecEnv(fitted_ensemble, start_states, horizon=4, n_envs=2, seed=2, termination_fn=terminate_if_positive),
        ]

    together, alone = envs(), envs()
    for env in together + alone:
        env.reset()
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(8):
        actions = [random_actions(env.num_envs, rng) for env in together]
        steps = step_model_envs(together, actions)
        for env, env_actions, (obs, rewards, dones, infos) in zip(alone, actions, steps):
            want_obs, want_rewards, want_dones, want_infos = env.step(env_actions)
            np.testing.assert_allclose(obs, want_obs, rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(rewards, want_rewards, rtol=1e-6, atol=1e-6)
            np.testing.assert_array_equal(dones, want_dones)
            for info, want in zip(infos, want_infos):
                assert info.keys() == want.keys()
                assert info["uncertainty"] == pytest.approx(want["uncertainty"], rel=1e-4, abs=1e-7)
                if "terminal_observation" in want:
                    np.testing.assert_allclose(info["terminal_observation"], want["terminal_observation"], atol=1e-6)
                    ends += 1
    assert ends > 0


def test_stepping_together_refuses_envs_it_cannot_step_as_one(fitted_ensemble, start_states):
    env = ModelEnvVecEnv(fitted_ensemble, start_states, n_envs=2, seed=0)
    other_model = ModelEnvVecEnv(copy_ensemble(fitted_ensemble), start_states, n_envs=2, seed=1)
    evaluation = ModelEnvVecEnv(fitted_ensemble, start_states, n_envs=2, seed=1, deterministic=True)
    actions = np.zeros((2, ACTION_DIM), dtype=np.float32)
    with pytest.raises(ValueError, match="one ensemble object"):
        step_model_envs([env, other_model], [actions, actions])
    with pytest.raises(ValueError, match="all stochastic or all deterministic"):
        step_model_envs([env, evaluation], [actions, actions])
    with pytest.raises(ValueError, match="same env twice"):
        step_model_envs([env, env], [actions, actions])
    with pytest.raises(ValueError, match="1 action arrays for 2 envs"):
        step_model_envs([env, evaluation], [actions])
    with pytest.raises(TypeError, match="VecMonitor"):
        step_model_envs([VecMonitor(env)], [actions])
    assert step_model_envs([], []) == []


def test_termination_function_ends_episodes_as_terminated(fitted_ensemble, start_states):
    def terminate_if_first_coordinate_positive(obs, actions, next_obs):
        return next_obs[:, 0] > 0.0

    env = ModelEnvVecEnv(
        fitted_ensemble, start_states, termination_fn=terminate_if_first_coordinate_positive, horizon=100, n_envs=64, seed=1
    )
    env.reset()
    _, _, dones, infos = env.step(random_actions(64, np.random.default_rng(1)))
    assert dones.any() and not dones.all()
    for done, info in zip(dones, infos):
        if done:
            assert info["terminal_observation"][0] > 0.0
            assert info["TimeLimit.truncated"] is False


def test_rollout_episodes_stop_counting_at_each_episodes_end(fitted_ensemble, start_states):
    from sb3_hip3.dynamics.rollouts import model_rollout_episodes, model_rollout_objectives

    def terminate_if_first_coordinate_positive(obs, actions, next_obs):
        return next_obs[:, 0] > 0.0

    class TanhPolicy:
        def predict(self, obs, deterministic=True):
            return np.tanh(obs[:, :ACTION_DIM]), None

    def make_env():
        return ModelEnvVecEnv(
            fitted_ensemble, start_states, termination_fn=terminate_if_first_coordinate_positive, horizon=6, n_envs=32, seed=4
        )

    episodes = model_rollout_episodes(TanhPolicy(), make_env(), kappa=2.0, gamma=0.9)
    # The twin env's first done per sub-env ends its episode; what it does after its auto-reset must not count.
    env = make_env()
    obs = env.reset()
    want = np.zeros((32, 3))
    alive = np.ones(32, dtype=bool)
    for t in range(6):
        obs, rewards, dones, infos = env.step(TanhPolicy().predict(obs)[0])
        utilities = np.exp(-np.array([info["uncertainty"] for info in infos]) / 2.0)
        want[alive] += np.stack([0.9**t * rewards, 0.9**t * utilities, np.ones(32)], axis=1)[alive]
        alive &= ~dones
    np.testing.assert_allclose(episodes, want)
    lengths = episodes[:, 2]
    assert (lengths < 6).any() and (lengths == 6).any() and lengths.min() >= 1
    np.testing.assert_array_equal(
        model_rollout_objectives(TanhPolicy(), make_env(), kappa=2.0, gamma=0.9), episodes[:, :2].mean(axis=0)
    )


def test_env_id_selects_the_family_termination_function(fitted_ensemble):
    from sb3_hip3.dynamics.termination import hopper_termination

    env = ModelEnvVecEnv(fitted_ensemble, np.zeros((1, OBS_DIM), dtype=np.float32), env_id="Hopper-v4", n_envs=1)
    assert env.termination_fn is hopper_termination


def test_seeding_reproduces_rollouts(fitted_ensemble, start_states):
    def rollout(seed):
        env = ModelEnvVecEnv(fitted_ensemble, start_states, horizon=2, n_envs=8, seed=seed)
        rng = np.random.default_rng(0)
        trajectory = [env.reset()]
        for _ in range(5):
            trajectory.append(env.step(random_actions(8, rng))[0])
        return np.stack(trajectory)

    np.testing.assert_array_equal(rollout(3), rollout(3))
    assert not np.array_equal(rollout(3), rollout(4))

    env = ModelEnvVecEnv(fitted_ensemble, start_states, horizon=2, n_envs=8, seed=99)
    env.seed(3)
    rng = np.random.default_rng(0)
    again = [env.reset()] + [env.step(random_actions(8, rng))[0] for _ in range(5)]
    np.testing.assert_array_equal(np.stack(again), rollout(3))


def test_deterministic_steps_follow_the_elite_mean(fitted_ensemble, start_states):
    env = ModelEnvVecEnv(fitted_ensemble, start_states, horizon=5, n_envs=16, deterministic=True, seed=0)
    obs = env.reset()
    actions = random_actions(16, np.random.default_rng(2))
    next_obs, rewards, _, infos = env.step(actions)
    expected_obs, expected_rewards, expected_u = fitted_ensemble.predict(obs, actions, deterministic=True)
    np.testing.assert_allclose(next_obs, expected_obs, rtol=1e-6)
    np.testing.assert_allclose(rewards, expected_rewards, rtol=1e-6)
    np.testing.assert_allclose([info["uncertainty"] for info in infos], expected_u, rtol=1e-6)


def test_start_state_source_can_be_swapped(fitted_ensemble, start_states):
    env = ModelEnvVecEnv(fitted_ensemble, start_states, horizon=1, n_envs=8, seed=0)
    env.reset()
    replacement = np.full((1, OBS_DIM), 0.25, dtype=np.float32)
    env.set_start_states(replacement)
    obs, _, dones, _ = env.step(random_actions(8, np.random.default_rng(0)))
    assert dones.all()
    np.testing.assert_array_equal(obs, np.repeat(replacement, 8, axis=0))

    calls = []

    def growing_buffer(n, rng):
        calls.append(n)
        return np.full((n, OBS_DIM), -0.5, dtype=np.float32)

    env.set_start_states(growing_buffer)
    obs = env.reset()
    assert calls == [8] and np.all(obs == -0.5)
    with pytest.raises(ValueError, match="start_states"):
        env.set_start_states(np.zeros((4, OBS_DIM + 1)))


def test_reward_fn_replaces_the_model_reward(fitted_ensemble, start_states):
    def mopo_penalty(obs, actions, next_obs, rewards, uncertainty):
        return rewards - 2.0 * uncertainty

    plain = ModelEnvVecEnv(fitted_ensemble, start_states, n_envs=16, deterministic=True, seed=0)
    penalized = ModelEnvVecEnv(fitted_ensemble, start_states, n_envs=16, deterministic=True, reward_fn=mopo_penalty, seed=0)
    plain.reset(), penalized.reset()
    actions = random_actions(16, np.random.default_rng(0))
    _, r_plain, _, infos = plain.step(actions)
    _, r_penalized, _, _ = penalized.step(actions)
    np.testing.assert_allclose(r_penalized, r_plain - 2.0 * np.array([i["uncertainty"] for i in infos]), rtol=1e-5)


def test_diverging_model_terminates_without_nan(fitted_ensemble, start_states, monkeypatch):
    env = ModelEnvVecEnv(fitted_ensemble, start_states, horizon=10, n_envs=4, seed=0)
    obs = env.reset()
    real_predict = fitted_ensemble.predict

    def half_nan(obs, actions, **kwargs):
        next_obs, rewards, u = real_predict(obs, actions, **kwargs)
        next_obs[:2] = np.nan
        rewards[:2] = np.inf
        return next_obs, rewards, u

    monkeypatch.setattr(fitted_ensemble, "predict", half_nan)
    new_obs, rewards, dones, infos = env.step(random_actions(4, np.random.default_rng(0)))
    assert dones.tolist() == [True, True, False, False]
    assert np.isfinite(new_obs).all() and np.isfinite(rewards).all()
    np.testing.assert_array_equal(infos[0]["terminal_observation"], obs[0])
    assert infos[0]["TimeLimit.truncated"] is False and rewards[0] == 0.0
    # A diverged step is maximally uncertain: u_hat = exp(-u / kappa) = 0, no pessimism reward for diverging.
    assert infos[0]["uncertainty"] == np.finfo(np.float32).max and np.exp(-infos[0]["uncertainty"] / 1.5) == 0.0


def test_sb3_sac_learns_the_model_reward(fitted_ensemble, start_states):
    env = VecMonitor(ModelEnvVecEnv(fitted_ensemble, start_states, horizon=1, n_envs=4, seed=0))
    model = SAC("MlpPolicy", env, learning_starts=100, batch_size=64, gradient_steps=2, seed=0, device="cpu")
    model.learn(1500)
    assert model.replay_buffer.size() > 0 and np.isfinite(model.replay_buffer.rewards[: model.replay_buffer.size()]).all()
    actions, _ = model.predict(start_states[:50], deterministic=True)
    # The model's reward is c . a - 0.1 ||s||^2: the learned policy must push its actions along c.
    alignment = actions @ (REWARD_DIRECTION / np.linalg.norm(REWARD_DIRECTION))
    # An untrained policy scores about 0, the best bounded action (1, -1) scores 1.34.
    assert alignment.mean() > 0.4
    assert (actions[:, 0] > 0).all() and (actions[:, 1] < 0).all()
    assert len(model.ep_info_buffer) > 0


def test_invalid_arguments(fitted_ensemble, start_states):
    with pytest.raises(ValueError, match="horizon"):
        ModelEnvVecEnv(fitted_ensemble, start_states, horizon=0)
    with pytest.raises(ValueError, match="non-finite"):
        ModelEnvVecEnv(fitted_ensemble, np.full((2, OBS_DIM), np.nan))
    with pytest.raises(ValueError, match="Unknown env family"):
        ModelEnvVecEnv(fitted_ensemble, start_states, env_id="CartPole-v1")
