import numpy as np
import pytest
import torch as th
from conftest import OBS_DIM, small_ensemble, synthetic_transitions

from sb3_hip3.dynamics.ensemble import ProbabilisticEnsemble


def test_beats_no_change_on_held_out_data(fitted_ensemble):
    test = synthetic_transitions(1000, seed=123)
    metrics = fitted_ensemble.evaluate(test)
    no_change_mse = float(((test["next_observations"] - test["observations"]) ** 2).mean())
    reward_variance = float(test["rewards"].var())
    assert metrics["obs_mse"] < 0.1 * no_change_mse
    assert metrics["reward_mse"] < 0.1 * reward_variance


def test_uncertainty_grows_off_the_data(fitted_ensemble):
    on = synthetic_transitions(1000, seed=7)
    off = synthetic_transitions(1000, seed=7, low=3.0, high=5.0)
    _, _, u_on = fitted_ensemble.predict(on["observations"], on["actions"])
    _, _, u_off = fitted_ensemble.predict(off["observations"], off["actions"])
    assert u_on.shape == (1000,) and np.all(u_on > 0)
    assert np.median(u_off) > 3.0 * np.median(u_on)


def test_fit_reports_holdout_metrics_and_elites():
    ensemble = small_ensemble(seed=1)
    metrics = ensemble.fit(synthetic_transitions(500, seed=1), max_epochs=5)
    assert metrics["n_holdout"] == 100 and metrics["n_train"] == 400
    assert metrics["epochs"] == 5
    assert len(metrics["elites"]) == 3
    per_model = np.array(metrics["holdout_mse_per_model"])
    # Elites are the members with the lowest holdout error.
    assert set(metrics["elites"]) == set(np.argsort(per_model)[:3].tolist())
    assert metrics["holdout_mse"] == pytest.approx(per_model[metrics["elites"]].mean())


def test_early_stopping_ends_training_before_the_cap():
    ensemble = small_ensemble(seed=2, patience=2)
    metrics = ensemble.fit(synthetic_transitions(400, seed=2), max_epochs=500)
    assert metrics["epochs"] < 500


def test_predict_shapes_deterministic_mean_and_sampling(fitted_ensemble):
    data = synthetic_transitions(64, seed=3)
    obs, actions = data["observations"], data["actions"]
    mean_obs, mean_r, u = fitted_ensemble.predict(obs, actions, deterministic=True)
    assert mean_obs.shape == (64, OBS_DIM) and mean_r.shape == (64,) and u.shape == (64,)
    assert mean_obs.dtype == np.float32
    again, _, _ = fitted_ensemble.predict(obs, actions, deterministic=True)
    np.testing.assert_array_equal(mean_obs, again)
    single_obs, single_r, _ = fitted_ensemble.predict(obs[0], actions[0], deterministic=True)
    assert single_obs.shape == (OBS_DIM,) and np.ndim(single_r) == 0
    np.testing.assert_allclose(single_obs, mean_obs[0], rtol=1e-5, atol=1e-6)

    g1, g2 = th.Generator().manual_seed(5), th.Generator().manual_seed(5)
    s1, _, _ = fitted_ensemble.predict(obs, actions, generator=g1)
    s2, _, _ = fitted_ensemble.predict(obs, actions, generator=g2)
    np.testing.assert_array_equal(s1, s2)
    s3, _, _ = fitted_ensemble.predict(obs, actions, generator=g1)
    assert not np.array_equal(s1, s3)
    # Samples scatter around the elite mean with the model's predicted spread.
    assert np.abs(s1 - mean_obs).mean() < 0.2


def test_predict_in_chunks_matches_one_pass(fitted_ensemble):
    data = synthetic_transitions(300, seed=4)
    full = fitted_ensemble.predict(data["observations"], data["actions"], deterministic=True)
    fitted_ensemble.predict_batch_size = 64
    try:
        chunked = fitted_ensemble.predict(data["observations"], data["actions"], deterministic=True)
    finally:
        fitted_ensemble.predict_batch_size = 16384
    for a, b in zip(full, chunked):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("deterministic", [False, True])
def test_batches_predicted_together_get_what_each_gets_alone(fitted_ensemble, deterministic):
    """One network pass over several batches; each batch draws its elites and noise as it would alone, chunk by chunk."""
    data = synthetic_transitions(150, seed=6)
    bounds = [(0, 40), (40, 110), (110, 113), (113, 150)]
    batches = [(data["observations"][lo:hi], data["actions"][lo:hi]) for lo, hi in bounds]
    fitted_ensemble.predict_batch_size = 32  # chunks that straddle the batches
    try:
        together = fitted_ensemble.predict_together(
            [(obs, actions, th.Generator().manual_seed(i)) for i, (obs, actions) in enumerate(batches)], deterministic
        )
        alone = [
            fitted_ensemble.predict(obs, actions, deterministic, generator=th.Generator().manual_seed(i))
            for i, (obs, actions) in enumerate(batches)
        ]
    finally:
        fitted_ensemble.predict_batch_size = 16384
    for got, want in zip(together, alone):
        for a, b in zip(got, want):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    if not deterministic:
        # The same rows with another batch's generator are other samples.
        other = fitted_ensemble.predict(*batches[1], generator=th.Generator().manual_seed(0))
        assert not np.allclose(other[0], together[1][0])
    with pytest.raises(ValueError, match="predict expects"):
        fitted_ensemble.predict_together([(data["observations"][:5], data["actions"][:4], None)])


def test_continued_training_adapts_to_new_data_and_keeps_normalizer():
    ensemble = small_ensemble(seed=5)
    ensemble.fit(synthetic_transitions(1000, seed=5), max_epochs=30)
    mean_before = ensemble.input_mean.clone()
    shifted = synthetic_transitions(1000, seed=6, low=1.0, high=2.5)
    error_before = ensemble.evaluate(shifted)["obs_mse"]
    ensemble.fit(shifted, max_epochs=30)
    assert ensemble.evaluate(shifted)["obs_mse"] < 0.5 * error_before
    th.testing.assert_close(ensemble.input_mean, mean_before)


def test_save_load_round_trip(tmp_path, fitted_ensemble):
    path = tmp_path / "model" / "ensemble.pt"
    fitted_ensemble.save(path)
    loaded = ProbabilisticEnsemble.load(path, device="cpu")
    assert loaded.elites.tolist() == fitted_ensemble.elites.tolist()
    assert loaded.hidden_sizes == fitted_ensemble.hidden_sizes
    data = synthetic_transitions(50, seed=8)
    for a, b in zip(
        fitted_ensemble.predict(data["observations"], data["actions"], deterministic=True),
        loaded.predict(data["observations"], data["actions"], deterministic=True),
    ):
        np.testing.assert_array_equal(a, b)
    stochastic = [
        model.predict(data["observations"], data["actions"], generator=th.Generator().manual_seed(1))[0]
        for model in (fitted_ensemble, loaded)
    ]
    np.testing.assert_array_equal(*stochastic)
    assert [p.name for p in path.parent.iterdir()] == ["ensemble.pt"]


def test_load_rejects_a_corrupted_file(tmp_path):
    path = tmp_path / "broken.pt"
    path.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="not a ProbabilisticEnsemble"):
        ProbabilisticEnsemble.load(path)
    with pytest.raises(FileNotFoundError):
        ProbabilisticEnsemble.load(tmp_path / "missing.pt")


def test_bad_inputs_are_named():
    ensemble = small_ensemble()
    data = synthetic_transitions(100, seed=9)
    with pytest.raises(ValueError, match="obs_dim=3"):
        ensemble.fit({**data, "observations": data["observations"][:, :2]})
    broken = {**data, "rewards": data["rewards"].copy()}
    broken["rewards"][3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        ensemble.fit(broken)
    with pytest.raises(ValueError, match="next_observations"):
        ensemble.fit({key: value for key, value in data.items() if key != "next_observations"})
    with pytest.raises(ValueError, match="predict expects"):
        ensemble.predict(data["observations"], data["actions"][:10])
    with pytest.raises(ValueError, match="uncertainty"):
        small_ensemble(uncertainty="variance")


def test_uncertainty_of_a_tensor_batch_is_predicts_uncertainty(fitted_ensemble):
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(40, fitted_ensemble.obs_dim)).astype(np.float32) * 3.0
    actions = rng.uniform(-1, 1, size=(40, fitted_ensemble.action_dim)).astype(np.float32)
    fitted_ensemble.predict_batch_size = 16  # three chunks
    try:
        u = fitted_ensemble.uncertainty_of(th.as_tensor(obs), th.as_tensor(actions))
    finally:
        fitted_ensemble.predict_batch_size = 16384
    assert u.shape == (40,)
    np.testing.assert_allclose(u.numpy(), fitted_ensemble.predict(obs, actions, deterministic=True)[2], rtol=1e-5)
