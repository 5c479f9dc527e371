"""The observation-based termination functions reproduce gymnasium v4's ``terminated`` flag."""

import gymnasium as gym
import numpy as np
import pytest

import sb3_hip3.envs  # noqa: F401  (registers the novel-task ids)
from sb3_hip3.dynamics.termination import (
    get_termination_fn,
    halfcheetah_termination,
    hopper_termination,
    walker2d_termination,
)

# Thresholds the functions check, per family: (observation column, threshold).
_THRESHOLDS = {
    "hopper": [(0, 0.7), (1, -0.2), (1, 0.2)],
    "walker2d": [(0, 0.8), (0, 2.0), (1, -1.0), (1, 1.0)],
}


def _rollout(env_id: str, n_steps: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Random-action transitions over as many episodes as fit in ``n_steps``: (obs, actions, next_obs, terminated)."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    observations, actions, next_observations, terminals = [], [], [], []
    for _ in range(n_steps):
        action = env.action_space.sample()
        next_obs, _, terminated, truncated, _ = env.step(action)
        observations.append(obs)
        actions.append(action)
        next_observations.append(next_obs)
        terminals.append(terminated)
        obs = env.reset()[0] if terminated or truncated else next_obs
    env.close()
    return np.array(observations), np.array(actions), np.array(next_observations), np.array(terminals)


def _forced_qpos(family: str, nq: int, rng: np.random.Generator) -> np.ndarray:
    """A ``qpos`` whose height and angle sit on, one ulp beside or around the health thresholds."""
    if family == "hopper":
        z_candidates = [0.7, np.nextafter(0.7, 0.0), np.nextafter(0.7, 1.0), 0.7 - 1e-9, 0.7 + 1e-9, 0.3, 1.25, 1e3]
        angle_candidates = [-0.2, 0.2, np.nextafter(0.2, 0.0), np.nextafter(-0.2, 0.0), np.nextafter(0.2, 1.0), 0.0, 0.1, -0.5]
    else:
        z_candidates = [0.8, 2.0, np.nextafter(0.8, 1.0), np.nextafter(0.8, 0.0), np.nextafter(2.0, 0.0), 1.25, 0.5, 2.5]
        angle_candidates = [-1.0, 1.0, np.nextafter(1.0, 0.0), np.nextafter(-1.0, 0.0), np.nextafter(1.0, 2.0), 0.0, -1.5]
    qpos = np.zeros(nq)
    qpos[0] = rng.uniform(-1.0, 1.0)
    qpos[1] = rng.choice(z_candidates)
    qpos[2] = rng.choice(angle_candidates)
    qpos[3:] = rng.uniform(-1.0, 1.0, size=nq - 3)
    if family == "hopper" and rng.random() < 0.25:
        # Hopper also bounds joint angles to (-100, 100): only observable through qpos, which is not clipped.
        qpos[3 + rng.integers(nq - 3)] = rng.choice([100.0, -100.0, np.nextafter(100.0, 0.0), 150.0])
    return qpos


@pytest.mark.parametrize("env_id", ["Hopper-v4", "Walker2d-v4", "HopperNovel-v4", "Walker2dNovel-v4"])
def test_matches_env_on_random_rollouts(env_id: str) -> None:
    obs, actions, next_obs, terminated = _rollout(env_id, n_steps=1000, seed=0)
    # Random actions make these envs fall within tens of steps, so both outcomes are well represented.
    assert terminated.sum() >= 10 and (~terminated).sum() >= 500
    fn = get_termination_fn(env_id)
    np.testing.assert_array_equal(fn(obs, actions, next_obs), terminated)
    # The datasets store float32; no value of these rollouts sits on a float32-rounded threshold.
    np.testing.assert_array_equal(fn(obs.astype(np.float32), actions, next_obs.astype(np.float32)), terminated)


@pytest.mark.parametrize("env_id", ["Hopper-v4", "Walker2d-v4"])
def test_matches_env_on_forced_states_and_steps_from_them(env_id: str) -> None:
    family = "hopper" if env_id.startswith("Hopper") else "walker2d"
    fn = get_termination_fn(env_id)
    rng = np.random.default_rng(1)
    env = gym.make(env_id).unwrapped
    env.reset(seed=1)
    env.action_space.seed(1)
    state_obs, state_terminated = [], []
    obs, actions, next_obs, step_terminated, velocity_observable = [], [], [], [], []
    for _ in range(300):
        qvel = rng.uniform(-5.0, 5.0, size=env.model.nv)
        env.set_state(_forced_qpos(family, env.model.nq, rng), qvel)
        state_obs.append(env._get_obs())
        state_terminated.append(env.terminated)
        action = env.action_space.sample()
        next_ob, _, terminated, _, _ = env.step(action)
        obs.append(state_obs[-1])
        actions.append(action)
        next_obs.append(next_ob)
        step_terminated.append(terminated)
        velocity_observable.append(family == "walker2d" or np.abs(env.data.qvel).max() < 100.0)
    state_obs_arr, expected = np.array(state_obs), np.array(state_terminated)
    assert 30 <= expected.sum() <= 270
    np.testing.assert_array_equal(fn(state_obs_arr, np.zeros((len(expected), 1)), state_obs_arr), expected)
    # A joint forced onto +-100 rad is thrown back far beyond Hopper's +-100 velocity bound, which the clipped
    # observation cannot show (see test_hopper_cannot_see_unclipped_velocity_bound): compare the other steps.
    observable = np.array(velocity_observable)
    assert observable.sum() >= 150
    predicted = fn(np.array(obs), np.array(actions), np.array(next_obs))
    np.testing.assert_array_equal(predicted[observable], np.array(step_terminated)[observable])


@pytest.mark.parametrize("family", ["hopper", "walker2d"])
def test_float32_is_exact_except_on_rounded_thresholds(family: str) -> None:
    fn = get_termination_fn(family)
    rng = np.random.default_rng(2)
    obs_dim = 11 if family == "hopper" else 17
    healthy_row = np.zeros(obs_dim)
    healthy_row[0] = 1.25
    rows = []
    for column, threshold in _THRESHOLDS[family]:
        # Within a few float32 ulps of the threshold, so many values round onto the float32 threshold itself.
        block = np.tile(healthy_row, (4000, 1))
        block[:, column] = threshold + rng.uniform(-3e-7, 3e-7, size=len(block)) * max(1.0, abs(threshold))
        block[:8, column] = threshold
        rows.append(block)
    obs64 = np.concatenate(rows)
    obs32 = obs64.astype(np.float32)
    on_rounded_threshold = np.zeros(len(obs32), dtype=bool)
    for column, threshold in _THRESHOLDS[family]:
        on_rounded_threshold |= obs32[:, column] == np.float32(threshold)
    no_actions = np.zeros((len(obs64), 1))
    exact, rounded = fn(obs64, no_actions, obs64), fn(obs32, no_actions, obs32)
    np.testing.assert_array_equal(rounded[~on_rounded_threshold], exact[~on_rounded_threshold])
    # The undecidable values count as terminated, including those whose float64 origin was healthy.
    assert rounded[on_rounded_threshold].all()
    assert (on_rounded_threshold & ~exact).any()


def test_hopper_cannot_see_unclipped_velocity_bound() -> None:
    env = gym.make("Hopper-v4").unwrapped
    env.reset(seed=0)
    qvel = np.zeros(env.model.nv)
    qvel[3] = 150.0
    env.set_state(env.init_qpos, qvel)
    obs = env._get_obs()[None]
    assert env.terminated
    assert obs[0, 5 + 3] == 10.0
    # The documented limitation: the observation clips qvel to +-10, so the +-100 bound can never fail here.
    assert not hopper_termination(obs, np.zeros((1, 3)), obs)[0]


@pytest.mark.parametrize(
    ("fn", "env_id"),
    [(hopper_termination, "Hopper-v4"), (walker2d_termination, "Walker2d-v4"), (halfcheetah_termination, "HalfCheetah-v4")],
)
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_non_finite_rows_terminate(fn, env_id: str, dtype: type) -> None:
    healthy_obs, _ = gym.make(env_id).reset(seed=0)
    next_obs = np.tile(healthy_obs, (7, 1)).astype(dtype)
    next_obs[1, -1] = np.nan
    next_obs[2, -1] = np.inf
    next_obs[3, -1] = -np.inf
    next_obs[4, 0] = np.nan
    next_obs[5, 1] = np.inf
    next_obs[6, :] = np.nan
    terminated = fn(next_obs, np.zeros((7, 1)), next_obs)
    assert terminated.dtype == np.bool_ and terminated.shape == (7,)
    np.testing.assert_array_equal(terminated, [False, True, True, True, True, True, True])


def test_halfcheetah_never_terminates_on_finite_data() -> None:
    obs, actions, next_obs, terminated = _rollout("HalfCheetah-v4", n_steps=1000, seed=0)
    assert not terminated.any()
    assert not halfcheetah_termination(obs, actions, next_obs).any()
    extreme = np.random.default_rng(3).choice([-1e30, 1e30, 0.0, -5.0], size=(100, 17))
    assert not halfcheetah_termination(extreme, actions[:100], extreme).any()
    float32_max = np.full((1, 17), np.finfo(np.float32).max, dtype=np.float32)
    assert not halfcheetah_termination(float32_max, actions[:1], float32_max).any()


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("Hopper-v4", hopper_termination),
        ("HopperNovel-v4", hopper_termination),
        ("hopper-medium-replay-v2", hopper_termination),
        ("walker2d", walker2d_termination),
        ("Walker2dNovel-v4", walker2d_termination),
        ("HalfCheetah-v4", halfcheetah_termination),
        ("HalfCheetahNovel-v4", halfcheetah_termination),
    ],
)
def test_get_termination_fn(name: str, expected) -> None:
    assert get_termination_fn(name) is expected


def test_get_termination_fn_unknown_names_the_id() -> None:
    with pytest.raises(ValueError, match="Ant-v4"):
        get_termination_fn("Ant-v4")


@pytest.mark.parametrize("shape", [(11,), (4, 12), (4, 17)])
def test_hopper_rejects_other_observation_layouts(shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match="exclude_current_positions_from_observation"):
        hopper_termination(np.zeros(shape), np.zeros((4, 3)), np.zeros(shape))


def test_empty_batch_and_integer_input() -> None:
    assert hopper_termination(np.zeros((0, 11)), np.zeros((0, 3)), np.zeros((0, 11))).shape == (0,)
    # An integer height of 1 m with everything else 0 is healthy for both families.
    for fn, obs_dim in [(hopper_termination, 11), (walker2d_termination, 17)]:
        next_obs = np.zeros((1, obs_dim), dtype=np.int64)
        next_obs[0, 0] = 1
        assert not fn(next_obs, np.zeros((1, 1)), next_obs)[0]
