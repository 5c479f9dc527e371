import dataclasses
import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import TINY_HIP3, as_offline_dataset, hopper_random_transitions
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_hip3.baselines import MBPO, MOPO, LinearScalarizationPool
from sb3_hip3.dynamics import ModelEnvVecEnv, ProbabilisticEnsemble
from sb3_hip3.dynamics.dyna import INITIAL_ROLLOUT_STATES, ModelReplayBuffer
from sb3_hip3.hip3.offline import ReferenceVectorJob, job_to_dict, same_job

SMALL_ENSEMBLE = {"n_models": 3, "n_elites": 2, "hidden_sizes": (32, 32), "device": "cpu"}


class PointMassEnv(gym.Env):
    """x' = x + 0.25 a, reward -x'^2, 25 steps from x ~ U(-2, 2): the best policy drives x to 0 and stays there."""

    observation_space = spaces.Box(-np.inf, np.inf, (1,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = float(self.np_random.uniform(-2, 2)), 0
        return np.array([self.x], dtype=np.float32), {}

    def step(self, action):
        self.x += 0.25 * float(np.clip(action[0], -1, 1))
        self.t += 1
        return np.array([self.x], dtype=np.float32), -(self.x**2), False, self.t >= 25, {}


def never_terminates(obs, actions, next_obs):
    return np.zeros(len(obs), dtype=bool)


def mean_return(model, n_episodes=20) -> float:
    env = PointMassEnv()
    env.reset(seed=123)
    return float(evaluate_policy(model, env, n_eval_episodes=n_episodes, deterministic=True, warn=False)[0])


def point_mass_dataset(n: int, seed: int) -> dict[str, np.ndarray]:
    env, rng = PointMassEnv(), np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    rows = {key: [] for key in ("observations", "actions", "rewards", "next_observations")}
    for _ in range(n):
        action = rng.uniform(-1, 1, size=1).astype(np.float32)
        next_obs, reward, _, truncated, _ = env.step(action)
        for key, value in zip(rows, (obs, action, reward, next_obs)):
            rows[key].append(value)
        obs = env.reset()[0] if truncated else next_obs
    return {key: np.asarray(value, dtype=np.float32) for key, value in rows.items()}


def point_mass_model_env(n: int, max_epochs: int, n_envs: int) -> tuple[dict[str, np.ndarray], ModelEnvVecEnv]:
    """n point-mass transitions and the 5-step model env (MOPO's) of the small ensemble fitted on them."""
    data = point_mass_dataset(n, seed=0)
    env = PointMassEnv()
    ensemble = ProbabilisticEnsemble(env.observation_space, env.action_space, seed=0, **SMALL_ENSEMBLE)
    ensemble.fit(data, max_epochs=max_epochs)
    observations = data["observations"]
    model_env = ModelEnvVecEnv(ensemble, observations, termination_fn=never_terminates, horizon=5, n_envs=n_envs, seed=0)
    return data, model_env


def make_mbpo(**kwargs) -> MBPO:
    defaults = {
        "termination_fn": never_terminates,
        "ensemble_kwargs": SMALL_ENSEMBLE,
        "model_train_freq": 100,
        "rollout_batch_size": 400,
        "model_fit_kwargs": {"max_epochs": 10},
        "learning_starts": 200,
        "gradient_steps": 2,
        "batch_size": 64,
        "policy_kwargs": {"net_arch": [32, 32]},
        "seed": 0,
        "device": "cpu",
    }
    return MBPO("MlpPolicy", DummyVecEnv([PointMassEnv]), **{**defaults, **kwargs})


@pytest.mark.slow
def test_mbpo_learns_and_round_trips(tmp_path):
    model = make_mbpo()
    before = mean_return(model)
    model.learn(1500)
    after = mean_return(model)
    # The untrained policy scores about -75 here, one that drives x to 0 and holds it about -4.
    assert after > before + 30 and after > -25
    assert model.replay_buffer.model_buffer is not None and model.replay_buffer.model_buffer.size() > 0
    model.save(tmp_path / "mbpo.zip")
    loaded = MBPO.load(tmp_path / "mbpo.zip", env=DummyVecEnv([PointMassEnv]), device="cpu", termination_fn=never_terminates)
    observations = np.linspace(-2, 2, 9, dtype=np.float32).reshape(-1, 1)
    np.testing.assert_array_equal(
        loaded.predict(observations, deterministic=True)[0], model.predict(observations, deterministic=True)[0]
    )
    actions = np.zeros_like(observations)
    np.testing.assert_allclose(
        loaded.ensemble.predict(observations, actions, deterministic=True)[0],
        model.ensemble.predict(observations, actions, deterministic=True)[0],
        rtol=1e-6,
    )


def test_mbpo_rollout_schedule():
    model = make_mbpo(rollout_schedule=(1, 3, 1, 5))
    callback = model._dyna_callback()
    assert callback.rollout_length == 5
    for steps, expected in ((0, 1), (1000, 1), (2000, 3), (3000, 5), (9000, 5)):
        callback.num_timesteps = steps
        assert callback.current_rollout_length() == expected


@pytest.mark.slow
def test_mopo_learns_offline_then_mbpo_fine_tunes(tmp_path):
    data, model_env = point_mass_model_env(2000, max_epochs=40, n_envs=10)
    ensemble = model_env.ensemble
    mopo = MOPO("MlpPolicy", model_env, penalty_coef=0.5, learning_starts=200, batch_size=64, seed=0, device="cpu")
    before = mean_return(mopo)
    mopo.learn(12_000)
    # The penalty is MOPO's: the model env's reward is r_hat - lambda u.
    assert model_env.reward_fn.penalty_coef == 0.5
    after = mean_return(mopo)
    assert after > before + 10

    mopo.save(tmp_path / "mopo.zip")
    other_env = ModelEnvVecEnv(ensemble, data["observations"], termination_fn=never_terminates, horizon=5, n_envs=2)
    # Loading with an env gives that env the saved lambda, not the constructor's default.
    assert MOPO.load(tmp_path / "mopo.zip", env=other_env, device="cpu").penalty_coef == 0.5
    assert other_env.reward_fn.penalty_coef == 0.5
    loaded = MOPO.load(tmp_path / "mopo.zip", device="cpu")
    observations = np.linspace(-2, 2, 9, dtype=np.float32).reshape(-1, 1)
    np.testing.assert_array_equal(
        loaded.predict(observations, deterministic=True)[0], mopo.predict(observations, deterministic=True)[0]
    )

    fine_tuned = MBPO.from_offline(
        mopo,
        DummyVecEnv([PointMassEnv]),
        ensemble,
        termination_fn=never_terminates,
        model_train_freq=100,
        rollout_batch_size=400,
        model_fit_kwargs={"max_epochs": 5},
        learning_starts=0,
        gradient_steps=1,
        batch_size=64,
        seed=0,
        device="cpu",
    )
    # MOPO + MBPO starts from the offline policy exactly.
    np.testing.assert_array_equal(
        fine_tuned.predict(observations, deterministic=True)[0], mopo.predict(observations, deterministic=True)[0]
    )
    fine_tuned.learn(300)
    assert mean_return(fine_tuned) > before + 10
    # A given ensemble's architecture travels with the zip.
    fine_tuned.save(tmp_path / "mopo_mbpo.zip")
    reloaded = MBPO.load(
        tmp_path / "mopo_mbpo.zip", env=DummyVecEnv([PointMassEnv]), device="cpu", termination_fn=never_terminates
    )
    assert reloaded.ensemble.hidden_sizes == (32, 32)
    np.testing.assert_array_equal(
        reloaded.predict(observations, deterministic=True)[0], fine_tuned.predict(observations, deterministic=True)[0]
    )


def test_mopo_bounds_its_temperature_through_learning_and_save_load(tmp_path):
    _, model_env = point_mass_model_env(500, max_epochs=2, n_envs=4)
    # An entropy target no 1-d action reaches drives alpha up at every update; SB3's own start is 2.0, above the bound.
    kwargs = {"ent_coef": "auto_2.0", "target_entropy": 5.0, "learning_rate": 1e-2, "learning_starts": 32, "seed": 0}
    mopo = MOPO("MlpPolicy", model_env, max_ent_coef=0.5, batch_size=32, device="cpu", **kwargs)
    assert mopo.log_ent_coef.exp().item() == pytest.approx(0.5)
    mopo.learn(400)
    assert mopo.log_ent_coef.exp().item() == pytest.approx(0.5)
    unbounded = MOPO("MlpPolicy", model_env, batch_size=32, device="cpu", **kwargs)
    unbounded.learn(400)
    assert unbounded.log_ent_coef.exp().item() > 2.0

    mopo.save(tmp_path / "mopo.zip")
    loaded = MOPO.load(tmp_path / "mopo.zip", env=model_env, device="cpu")
    assert loaded.max_ent_coef == 0.5
    loaded.learn(200, reset_num_timesteps=False)
    assert loaded.log_ent_coef.exp().item() == pytest.approx(0.5)


def test_mopo_mixes_its_share_of_real_transitions_into_every_batch():
    data, model_env = point_mass_model_env(500, max_epochs=2, n_envs=4)
    # Real rewards of 100 and a termination on every other row: no model transition (reward -x^2 - lambda u) has either.
    terminals = np.arange(500) % 2 == 0
    marked = {**data, "rewards": np.full(500, 100.0, np.float32), "terminals": terminals}
    mopo = MOPO("MlpPolicy", model_env, real_ratio=0.25, learning_starts=10_000, seed=0, device="cpu")
    with pytest.raises(RuntimeError, match="set_dataset"):
        mopo.replay_buffer.sample(64)
    mopo.set_dataset(as_offline_dataset(marked))
    mopo.learn(200)
    batch = mopo.replay_buffer.sample(64)
    real = batch.rewards[:, 0] == 100.0
    assert int(real.sum()) == 16
    with pytest.raises(ValueError, match="VecNormalize"):
        mopo.replay_buffer.sample(64, env=VecNormalize(model_env))
    # The real rows keep the dataset's terminations; the model rollouts here never terminate.
    assert 0 < float(batch.dones[real].mean()) < 1
    assert float(batch.dones[~real].sum()) == 0.0
    np.testing.assert_array_equal(
        np.isin(batch.observations[real, 0].numpy(), data["observations"][:, 0]), np.ones(16, dtype=bool)
    )

    unmixed = MOPO("MlpPolicy", model_env, device="cpu")
    with pytest.raises(ValueError, match="mixes no real data"):
        unmixed.set_dataset(as_offline_dataset(marked))
    two_dims = np.zeros((500, 2), np.float32)
    wrong_shape = {**marked, "observations": two_dims, "next_observations": two_dims}
    with pytest.raises(ValueError, match="observations have shape"):
        mopo.set_dataset(as_offline_dataset(wrong_shape))


def test_mopo_needs_a_model_env():
    with pytest.raises(TypeError, match="ModelEnvVecEnv"):
        MOPO("MlpPolicy", DummyVecEnv([PointMassEnv]))


def test_linear_scalarization_pool(tmp_path):
    dataset = as_offline_dataset(hopper_random_transitions(1500, seed=1))
    kwargs = {key: value for key, value in TINY_HIP3.items() if key != "n_reference_vectors"}
    pool = LinearScalarizationPool("Hopper-v4", penalties=(0.0, 2.0), run_dir=str(tmp_path / "run"), **kwargs)
    pool.learn_offline(dataset)
    assert len(pool.pool) == 4 and all(isinstance(entry.load_model("cpu", SAC), SAC) for entry in pool.pool)
    assert not any(hasattr(entry.load_model("cpu", SAC), "reference_vector") for entry in pool.pool)
    pool.finetune("Hopper-v4", total_timesteps=150)
    pool.save(tmp_path / "ls.zip")
    loaded = LinearScalarizationPool.load(tmp_path / "ls.zip", device="cpu")
    assert loaded.penalties == (0.0, 2.0)
    observations = dataset.observations[:10]
    np.testing.assert_array_equal(loaded.predict(observations)[0], pool.predict(observations)[0])
    # Each job records the learner it trained and the reward it trained on.
    with open(tmp_path / "run" / "offline" / "ref1" / "job.json") as file:
        recorded = json.load(file)
    assert recorded["algorithm"] == "stable_baselines3.sac.sac.SAC"
    assert recorded["reward_fn"] == "UncertaintyPenalty(penalty_coef=2.0)"
    # The pool's own settings stay (kappa scores every snapshot's J_u as HiP3's do).
    assert recorded["mosaic_kwargs"]["kappa"] == pool.kappa_value


def test_a_job_description_of_an_earlier_version_is_the_same_job():
    job = ReferenceVectorJob(
        index=0, reference_vector=(0.9, 0.1), plus=(0.95, 0.05), minus=(0.85, 0.15), job_dir="a", ensemble_path="m.pt",
        start_states_path="s.npy", env_id="Hopper-v4", n_global_blocks=2, n_local_blocks=1, block_steps=10,
        rollout_length=5, rollout_batch_size=4, n_model_eval_rollouts=4, model_eval_horizon=5, seed=0,
    )  # fmt: skip
    description = job_to_dict(job)
    # MOSAIC's defaults leave the new fields out; the LS pool's old flag, null on every MOSAIC job, is that same job.
    assert not {"algorithm", "reward_fn", "penalty_coef", "job_dir"} & set(description)
    assert same_job({**description, "penalty_coef": None}, description)
    assert not same_job({**description, "penalty_coef": 0.5}, description)
    assert not same_job({**description, "block_steps": 20}, description)
    # Where the job ran is not part of it.
    assert job_to_dict(dataclasses.replace(job, job_dir="b", device="cuda")) == description


def test_model_buffer_samples_only_its_retained_window():
    buffer = ModelReplayBuffer(10, obs_dim=1, action_dim=1, device="cpu", seed=0)
    values = np.arange(14, dtype=np.float32)[:, None]
    for start in (0, 7):  # 14 transitions into 10 slots: 0..3 are overwritten
        chunk = values[start : start + 7]
        buffer.add_batch(chunk, chunk, chunk[:, 0], chunk, np.zeros(7, dtype=np.float32))
    assert buffer.size() == 10
    assert set(buffer.sample(500).observations[:, 0].tolist()) == set(range(4, 14))
    buffer.retained = 3
    assert buffer.size() == 3
    assert set(buffer.sample(500).observations[:, 0].tolist()) == {11.0, 12.0, 13.0}


def test_mbpo_model_buffer_follows_the_current_rollout_length():
    # MBPO sizes D_M from the current k: 400 rollouts x k x 1 epoch (10 updates of 100 steps per epoch of 1000).
    model = make_mbpo(rollout_schedule=(0, 2, 1, 3), model_retain_epochs=1)
    callback = model._dyna_callback()
    assert callback.model_buffer_capacity == 400 * 3 * 10
    assert [callback.retained_transitions(k) for k in (1, 3)] == [4000, 12000]


def test_pretrained_model_fills_the_model_buffer_before_its_first_update():
    data = point_mass_dataset(1000, seed=0)
    env = PointMassEnv()
    ensemble = ProbabilisticEnsemble(env.observation_space, env.action_space, seed=0, **SMALL_ENSEMBLE)
    ensemble.fit(data, max_epochs=5)
    sizes = {}
    for initial_states in (None, 30):
        model = make_mbpo(ensemble=ensemble, initial_rollout_states=initial_states, learning_starts=0, model_train_freq=1000)
        model.learn(60)
        sizes[initial_states] = model.replay_buffer.model_buffer.size()
    # Without it D_M waits for the first model update (step 1000); with it, one batch of rollouts at 30 real states.
    assert sizes == {None: 0, 30: 400}
    offline = SAC("MlpPolicy", DummyVecEnv([PointMassEnv]), policy_kwargs={"net_arch": [32, 32]}, seed=0, device="cpu")
    fine_tuned = MBPO.from_offline(offline, DummyVecEnv([PointMassEnv]), ensemble, termination_fn=never_terminates)
    assert fine_tuned.initial_rollout_states == INITIAL_ROLLOUT_STATES


def test_mbpo_from_offline_refits_the_model_in_the_offline_input_space():
    data = point_mass_dataset(1000, seed=0)
    env = PointMassEnv()
    means = {}
    for start in ("offline", "scratch"):
        ensemble = ProbabilisticEnsemble(env.observation_space, env.action_space, seed=0, **SMALL_ENSEMBLE)
        # Offline data of another range than the online steps, so a refit normalizer would move.
        ensemble.fit({key: value * 0.25 for key, value in data.items()}, max_epochs=2)
        offline_mean, offline_mse = ensemble.input_mean.clone(), ensemble.holdout_mse.copy()
        kwargs = {"termination_fn": never_terminates, "model_train_freq": 50, "rollout_batch_size": 20,
                  "model_fit_kwargs": {"max_epochs": 1}, "learning_starts": 0, "seed": 0, "device": "cpu"}  # fmt: skip
        if start == "offline":
            offline = SAC("MlpPolicy", DummyVecEnv([PointMassEnv]), policy_kwargs={"net_arch": [32, 32]}, seed=0, device="cpu")
            model = MBPO.from_offline(offline, DummyVecEnv([PointMassEnv]), ensemble, **kwargs)
        else:
            model = MBPO(
                "MlpPolicy", DummyVecEnv([PointMassEnv]), ensemble=ensemble, policy_kwargs={"net_arch": [32, 32]}, **kwargs
            )
        model.learn(60)
        # The model was refit on the online steps (step 50) ...
        assert not np.array_equal(ensemble.holdout_mse, offline_mse)
        means[start] = (offline_mean, ensemble.input_mean)
    # ... in the offline normalizer's space, where its warm-started weights were trained; from scratch it re-standardizes.
    torch.testing.assert_close(means["offline"][1], means["offline"][0])
    assert not torch.allclose(means["scratch"][1], means["scratch"][0])


def test_mbpo_load_keeps_the_fitted_normalizer_for_the_next_fit(tmp_path):
    data = point_mass_dataset(500, seed=0)
    env = PointMassEnv()
    ensemble = ProbabilisticEnsemble(env.observation_space, env.action_space, seed=0, **SMALL_ENSEMBLE)
    ensemble.fit(data, max_epochs=2)
    model = make_mbpo(ensemble=ensemble, model_fit_kwargs={"max_epochs": 1, "refit_normalizer": False})
    model.save(tmp_path / "mbpo.zip")
    loaded = MBPO.load(tmp_path / "mbpo.zip", env=DummyVecEnv([PointMassEnv]), device="cpu", termination_fn=never_terminates)
    assert loaded.ensemble.normalizer_fitted
    mean = loaded.ensemble.input_mean.clone()
    # A refit on data of another range keeps the offline normalizer (refit_normalizer=False), as before the save.
    shifted = {key: value + 3.0 if key in ("observations", "next_observations") else value for key, value in data.items()}
    loaded.ensemble.fit(shifted, max_epochs=1, refit_normalizer=False)
    torch.testing.assert_close(loaded.ensemble.input_mean, mean)


def test_ls_pool_refuses_the_tradeoff_online_objective_and_lockstep_training():
    # Its SAC arms have no Q_u critic to keep a trade-off with.
    with pytest.raises(ValueError, match="online_objective"):
        LinearScalarizationPool("Hopper-v4", penalties=(0.0, 1.0), online_objective="tradeoff")
    with pytest.raises(ValueError, match="pool_trainer must be 'process'"):
        LinearScalarizationPool("Hopper-v4", penalties=(0.0, 1.0), pool_trainer="batched")
