import gymnasium as gym
import numpy as np
import pytest
from conftest import TINY_HIP3, as_offline_dataset, hopper_random_transitions

from sb3_hip3.baselines import MBPO, LinearScalarizationPool
from sb3_hip3.hip3 import HiP3
from sb3_hip3.recipes import fit_ensemble, make_online_learner, make_pool_builder, train_mopo


def test_each_online_learner_is_the_class_its_name_says_with_the_given_settings():
    env = gym.make("Hopper-v4")
    settings = {"learning_rate": 1e-3, "batch_size": 32, "policy_kwargs": {"net_arch": [16]}, "learning_starts": 7}
    sac = make_online_learner("sac", env, "Hopper-v4", settings, seed=0, device="cpu")
    mbpo = make_online_learner("mbpo", env, "Hopper-v4", {**settings, "model_train_freq": 50}, seed=0, device="cpu")
    assert type(sac).__name__ == "SAC" and isinstance(mbpo, MBPO) and mbpo.model_train_freq == 50
    assert (sac.learning_rate, sac.batch_size, sac.learning_starts) == (1e-3, 32, 7)
    with pytest.raises(ValueError, match="pass offline=\\(mopo, ensemble\\)"):
        make_online_learner("mopo_mbpo", env, "Hopper-v4", settings)
    with pytest.raises(ValueError, match="Unknown online learner 'td3'"):
        make_online_learner("td3", env, "Hopper-v4", settings)


def test_mopo_mbpo_starts_from_the_offline_policy_and_model():
    env = gym.make("Hopper-v4")
    dataset = as_offline_dataset(hopper_random_transitions(300, seed=0))
    ensemble = fit_ensemble(
        "Hopper-v4", dataset, {"n_models": 2, "n_elites": 1, "hidden_sizes": (16,)}, {"max_epochs": 2}, seed=0, device="cpu"
    )
    offline = make_online_learner("sac", env, "Hopper-v4", {"policy_kwargs": {"net_arch": [16]}}, seed=1, device="cpu")
    online = make_online_learner("mopo_mbpo", env, "Hopper-v4", {}, offline=(offline, ensemble), seed=2, device="cpu")
    assert online.ensemble is ensemble
    observations = dataset.observations[:8]
    np.testing.assert_array_equal(
        online.predict(observations, deterministic=True)[0], offline.predict(observations, deterministic=True)[0]
    )


def test_train_mopo_gives_a_mixing_mopo_the_dataset_and_its_settings(tmp_path):
    dataset = as_offline_dataset(hopper_random_transitions(300, seed=0))
    ensemble = fit_ensemble(
        "Hopper-v4", dataset, {"n_models": 2, "n_elites": 1, "hidden_sizes": (16,)}, {"max_epochs": 2}, seed=0, device="cpu"
    )
    sac_kwargs = {"policy_kwargs": {"net_arch": [16]}, "batch_size": 20, "learning_starts": 5}
    mopo = train_mopo(
        ensemble, dataset, "Hopper-v4", rollout_length=3, rollout_batch_size=4, penalty_coef=2.0, updates=10,
        sac_kwargs={**sac_kwargs, "real_ratio": 0.25, "max_ent_coef": 0.5}, log_dir=str(tmp_path / "logs"), seed=0,
        device="cpu",
    )  # fmt: skip
    assert (mopo.penalty_coef, mopo.real_ratio, mopo.max_ent_coef, mopo.num_timesteps) == (2.0, 0.25, 0.5, 40)
    assert mopo.replay_buffer.dataset is not None and mopo.replay_buffer.dataset.size() == 300
    batch = mopo.replay_buffer.sample(20)
    # The first 5 rows are real: the dataset's own transitions, rewards unpenalized.
    np.testing.assert_array_equal(np.isin(batch.rewards[:5, 0].numpy(), dataset.rewards), np.ones(5, dtype=bool))
    plain = train_mopo(
        ensemble, dataset, "Hopper-v4", rollout_length=3, rollout_batch_size=4, penalty_coef=2.0, updates=10,
        sac_kwargs=sac_kwargs, log_dir=str(tmp_path / "plain"), seed=0, device="cpu",
    )  # fmt: skip
    assert plain.real_ratio == 0.0 and type(plain.replay_buffer).__name__ == "ReplayBuffer"


def test_pool_builders_by_name(tmp_path):
    hip3 = make_pool_builder("hip3", "Hopper-v4", dict(TINY_HIP3), run_dir=str(tmp_path / "hip3"))
    settings = {key: value for key, value in TINY_HIP3.items() if key != "n_reference_vectors"}
    ls_pool = make_pool_builder("ls_pool", "Hopper-v4", {**settings, "penalties": [0.0, 1.0]}, run_dir=str(tmp_path / "ls"))
    assert type(hip3) is HiP3 and isinstance(ls_pool, LinearScalarizationPool) and ls_pool.penalties == (0.0, 1.0)
    with pytest.raises(ValueError, match="Unknown pool builder 'p3'"):
        make_pool_builder("p3", "Hopper-v4", {})
