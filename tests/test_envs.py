"""The novel-task envs (paper Appendix A.9): registration, knobs, physics, rewards and pickling."""

import copy
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import SubprocVecEnv

from sb3_hip3.common.families import KNOWN_FAMILIES
from sb3_hip3.envs import (
    NOVEL_ENV_IDS,
    NOVEL_TASK_KWARGS,
    HalfCheetahNovelEnv,
    HopperNovelEnv,
    Walker2dNovelEnv,
    novel_env_id,
    register_novel_envs,
)

# (family, base id, novel id, novel class, the base env's values of the knobs).
CASES = [
    (
        "hopper",
        "Hopper-v4",
        "HopperNovel-v4",
        HopperNovelEnv,
        dict(gravity=-9.81, friction_scale=1.0, forward_reward_weight=1.0, ctrl_cost_weight=1e-3, reset_noise_scale=5e-3),
    ),
    (
        "halfcheetah",
        "HalfCheetah-v4",
        "HalfCheetahNovel-v4",
        HalfCheetahNovelEnv,
        dict(gravity=-9.81, friction_scale=1.0, forward_reward_weight=1.0, ctrl_cost_weight=0.1, reset_noise_scale=0.1),
    ),
    (
        "walker2d",
        "Walker2d-v4",
        "Walker2dNovel-v4",
        Walker2dNovelEnv,
        dict(gravity=-9.81, friction_scale=1.0, forward_reward_weight=1.0, ctrl_cost_weight=1e-3, reset_noise_scale=5e-3),
    ),
]
CASE_IDS = [case[0] for case in CASES]
KNOBS = ["gravity", "friction_scale", "forward_reward_weight", "ctrl_cost_weight", "reset_noise_scale"]
EXPECTED_RESET_NOISE = {"hopper": 0.1, "halfcheetah": 0.2, "walker2d": 0.05}


def _rollout(env: gym.Env, actions: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Observations (reset one included) and rewards of an open-loop action sequence, stopping at an episode end."""
    obs, _ = env.reset(seed=seed)
    observations, rewards = [obs], []
    for action in actions:
        obs, reward, terminated, truncated, _ = env.step(action)
        observations.append(obs)
        rewards.append(reward)
        if terminated or truncated:
            break
    return np.array(observations), np.array(rewards)


def _random_actions(env: gym.Env, n_steps: int, seed: int) -> np.ndarray:
    env.action_space.seed(seed)
    return np.array([env.action_space.sample() for _ in range(n_steps)])


def _assert_novel_model(env: gym.Env, base_friction: np.ndarray, gravity: float = -11.5, friction_scale: float = 1.2) -> None:
    model = env.unwrapped.model
    np.testing.assert_array_equal(model.opt.gravity, [0.0, 0.0, gravity])
    np.testing.assert_array_equal(model.geom_friction, base_friction * friction_scale)


def test_registration_is_idempotent() -> None:
    specs = {env_id: gym.spec(env_id) for env_id in NOVEL_ENV_IDS.values()}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        register_novel_envs()
        register_novel_envs()
    for env_id, spec in specs.items():
        assert gym.spec(env_id) is spec
        assert spec.max_episode_steps == 1000


@pytest.mark.parametrize(("family", "base_id", "novel_id", "env_cls", "base_knobs"), CASES, ids=CASE_IDS)
def test_defaults_are_the_novel_task(family, base_id, novel_id, env_cls, base_knobs) -> None:
    env, base_env = gym.make(novel_id), gym.make(base_id)
    unwrapped = env.unwrapped
    assert type(unwrapped) is env_cls
    assert isinstance(unwrapped, type(base_env.unwrapped))
    base_friction = base_env.unwrapped.model.geom_friction.copy()
    assert (unwrapped.gravity, unwrapped.friction_scale) == (-11.5, 1.2)
    assert unwrapped._forward_reward_weight == 0.85
    assert unwrapped._ctrl_cost_weight == 0.2
    assert unwrapped._reset_noise_scale == EXPECTED_RESET_NOISE[family]
    assert NOVEL_TASK_KWARGS[family] == {
        "gravity": -11.5,
        "friction_scale": 1.2,
        "forward_reward_weight": 0.85,
        "ctrl_cost_weight": 0.2,
        "reset_noise_scale": EXPECTED_RESET_NOISE[family],
    }
    _assert_novel_model(env, base_friction)
    # The changes live on the model, which neither reset nor stepping rebuilds.
    env.reset(seed=0)
    for action in _random_actions(env, 20, seed=0):
        env.step(action)
    env.reset(seed=1)
    _assert_novel_model(env, base_friction)
    # Spaces are the v4 env's.
    assert env.observation_space == base_env.observation_space
    assert env.action_space == base_env.action_space


def test_novel_task_kwargs_are_what_a_default_novel_env_is_built_with() -> None:
    assert set(NOVEL_TASK_KWARGS) == set(KNOWN_FAMILIES)
    for family, _, novel_id, _, _ in CASES:
        env = gym.make(novel_id).unwrapped
        built = {
            "gravity": float(env.model.opt.gravity[2]),
            "friction_scale": env.friction_scale,
            "forward_reward_weight": env._forward_reward_weight,
            "ctrl_cost_weight": env._ctrl_cost_weight,
            "reset_noise_scale": env._reset_noise_scale,
        }
        assert built == pytest.approx(NOVEL_TASK_KWARGS[family]), family
        env.close()


@pytest.mark.parametrize(("family", "base_id", "novel_id", "env_cls", "base_knobs"), CASES, ids=CASE_IDS)
@pytest.mark.parametrize("knob", KNOBS)
def test_each_knob_is_settable_on_its_own(family, base_id, novel_id, env_cls, base_knobs, knob) -> None:
    env = gym.make(novel_id, **{knob: base_knobs[knob]})
    expected = dict(NOVEL_TASK_KWARGS[family], **{knob: base_knobs[knob]})
    unwrapped = env.unwrapped
    assert unwrapped.gravity == expected["gravity"]
    assert unwrapped.friction_scale == expected["friction_scale"]
    assert unwrapped._forward_reward_weight == expected["forward_reward_weight"]
    assert unwrapped._ctrl_cost_weight == expected["ctrl_cost_weight"]
    assert unwrapped._reset_noise_scale == expected["reset_noise_scale"]
    env.reset(seed=0)
    _assert_novel_model(env, gym.make(base_id).unwrapped.model.geom_friction, expected["gravity"], expected["friction_scale"])


@pytest.mark.parametrize(("family", "base_id", "novel_id", "env_cls", "base_knobs"), CASES, ids=CASE_IDS)
def test_base_knob_values_reproduce_the_base_env(family, base_id, novel_id, env_cls, base_knobs) -> None:
    # Nothing but the knobs differs: with the base env's values the trajectory is bit-for-bit the base env's.
    base_env = gym.make(base_id)
    actions = _random_actions(base_env, 150, seed=0)
    base_obs, base_rewards = _rollout(base_env, actions, seed=0)
    obs, rewards = _rollout(gym.make(novel_id, **base_knobs), actions, seed=0)
    np.testing.assert_array_equal(obs, base_obs)
    np.testing.assert_array_equal(rewards, base_rewards)


@pytest.mark.parametrize(("family", "base_id", "novel_id", "env_cls", "base_knobs"), CASES, ids=CASE_IDS)
@pytest.mark.parametrize("knob", ["gravity", "friction_scale", None])
def test_novel_physics_changes_the_rollout(family, base_id, novel_id, env_cls, base_knobs, knob) -> None:
    """One physics knob at its novel value (or all knobs, ``None``) gives a different trajectory under the same seed."""
    base_env = gym.make(base_id)
    actions = _random_actions(base_env, 100, seed=0)
    base_obs, _ = _rollout(base_env, actions, seed=0)
    kwargs = {} if knob is None else dict(base_knobs, **{knob: NOVEL_TASK_KWARGS[family][knob]})
    obs, _ = _rollout(gym.make(novel_id, **kwargs), actions, seed=0)
    n_steps = min(len(obs), len(base_obs))
    assert n_steps > 10
    assert np.abs(obs[:n_steps] - base_obs[:n_steps]).max() > 1e-3


@pytest.mark.parametrize(("family", "base_id", "novel_id", "env_cls", "base_knobs"), CASES, ids=CASE_IDS)
def test_reward_is_novel_weighted(family, base_id, novel_id, env_cls, base_knobs) -> None:
    env = gym.make(novel_id)
    env.reset(seed=0)
    n_checked = 0
    for action in _random_actions(env, 100, seed=0):
        _, reward, terminated, truncated, info = env.step(action)
        forward, ctrl = 0.85 * info["x_velocity"], 0.2 * np.sum(np.square(action))
        if family == "halfcheetah":
            assert info["reward_run"] == pytest.approx(forward, rel=1e-12)
            assert info["reward_ctrl"] == pytest.approx(-ctrl, rel=1e-12)
            assert reward == pytest.approx(forward - ctrl, rel=1e-12, abs=1e-12)
        else:
            # healthy_reward is 1 on every step, the terminal one included, with terminate_when_unhealthy=True.
            assert reward == pytest.approx(forward + 1.0 - ctrl, rel=1e-12, abs=1e-12)
        n_checked += 1
        if terminated or truncated:
            break
    assert n_checked >= 5


@pytest.mark.parametrize(("family", "base_id", "novel_id", "env_cls", "base_knobs"), CASES, ids=CASE_IDS)
def test_reset_noise_is_scaled(family, base_id, novel_id, env_cls, base_knobs) -> None:
    # Both reset noises (uniform on qpos, uniform or Gaussian on qvel) are linear in the scale for a given seed.
    base_env, env = gym.make(base_id).unwrapped, gym.make(novel_id).unwrapped
    ratio = EXPECTED_RESET_NOISE[family] / base_knobs["reset_noise_scale"]
    for seed in range(3):
        base_env.reset(seed=seed)
        env.reset(seed=seed)
        for attr, init in [("qpos", env.init_qpos), ("qvel", env.init_qvel)]:
            base_noise = getattr(base_env.data, attr) - init
            np.testing.assert_allclose(getattr(env.data, attr) - init, ratio * base_noise, rtol=1e-9, atol=1e-12)
        assert np.abs(env.data.qpos - env.init_qpos).max() <= EXPECTED_RESET_NOISE[family]


@pytest.mark.parametrize(("family", "base_id", "novel_id", "env_cls", "base_knobs"), CASES, ids=CASE_IDS)
def test_pickle_and_deepcopy_keep_every_argument(family, base_id, novel_id, env_cls, base_knobs) -> None:
    kwargs = dict(gravity=-10.0, friction_scale=1.5, ctrl_cost_weight=0.3, exclude_current_positions_from_observation=False)
    env = gym.make(novel_id, **kwargs)
    base_friction = gym.make(base_id).unwrapped.model.geom_friction
    for restored in [pickle.loads(pickle.dumps(env)).unwrapped, copy.deepcopy(env.unwrapped)]:
        assert type(restored) is env_cls
        assert (restored.gravity, restored.friction_scale, restored._ctrl_cost_weight) == (-10.0, 1.5, 0.3)
        assert restored._reset_noise_scale == EXPECTED_RESET_NOISE[family]
        # A base-env keyword argument passes through and survives: the observation then includes x.
        assert restored.observation_space.shape == (env.observation_space.shape[0],) == (18 if family != "hopper" else 12,)
        _assert_novel_model(restored, base_friction, -10.0, 1.5)
        restored.reset(seed=0)
        _assert_novel_model(restored, base_friction, -10.0, 1.5)


@pytest.mark.filterwarnings("ignore:.*Box observation space m.* value is -?infinity")
@pytest.mark.parametrize(("family", "base_id", "novel_id", "env_cls", "base_knobs"), CASES, ids=CASE_IDS)
def test_passes_gymnasium_env_checker(family, base_id, novel_id, env_cls, base_knobs) -> None:
    check_env(gym.make(novel_id).unwrapped, skip_render_check=True)


def test_subproc_vec_env() -> None:
    # Workers are started with forkserver and do not inherit the registry; the "module:" prefix makes gymnasium import
    # sb3_hip3.envs (which registers the ids) in each of them.
    vec_env = make_vec_env("sb3_hip3.envs:HopperNovel-v4", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv)
    try:
        assert vec_env.reset().shape == (2, 11)
        assert vec_env.get_attr("gravity") == [-11.5, -11.5]
        vec_env.step(np.zeros((2, 3)))
    finally:
        vec_env.close()


@pytest.mark.parametrize("bad_kwargs", [{"friction_scale": -1.0}, {"friction_scale": float("nan")}, {"gravity": float("inf")}])
def test_rejects_invalid_knobs(bad_kwargs) -> None:
    with pytest.raises(ValueError, match=next(iter(bad_kwargs))):
        HopperNovelEnv(**bad_kwargs)


def test_novel_env_id() -> None:
    assert novel_env_id("Hopper-v4") == "HopperNovel-v4"
    assert novel_env_id("HalfCheetah-v4") == "HalfCheetahNovel-v4"
    assert novel_env_id("Walker2d-v4") == "Walker2dNovel-v4"
    assert novel_env_id("HopperNovel-v4") == "HopperNovel-v4"
    for unknown in ["Hopper-v5", "Ant-v4", "hopper"]:
        with pytest.raises(ValueError, match=unknown):
            novel_env_id(unknown)
