import os

import numpy as np
import pytest
import torch as th
from conftest import make_mosaic, model_env_mosaic
from stable_baselines3.common.utils import polyak_update as sb3_polyak_update
from stable_baselines3.common.vec_env import DummyVecEnv
from torch.nn import functional as F

from sb3_hip3.envs.tradeoff import OneStepTradeoffEnv
from sb3_hip3.mosaic import MOSAIC
from sb3_hip3.mosaic import mosaic as mosaic_module
from sb3_hip3.mosaic.mosaic import alignment, ascent_weights, correction_weights, polyak_update


class NoUncertaintyEnv(OneStepTradeoffEnv):
    def step(self, action):
        obs, reward, terminated, truncated, _ = super().step(action)
        return obs, reward, terminated, truncated, {}


def test_alignment_scales():
    v = th.tensor([0.3, 0.7])
    assert alignment(2 * v, v).item() == pytest.approx(1.0)
    assert alignment(th.tensor([1.0, 0.0]), th.tensor([0.0, 1.0])).item() == pytest.approx(0.0, abs=1e-7)
    assert alignment(3 * v, v, "kl").item() == pytest.approx(0.0, abs=1e-7)
    assert -np.log(2) <= alignment(th.tensor([1.0, 1e-6]), v, "kl").item() < -0.5


def test_correction_ascends_the_lagging_objective():
    v = np.array([0.7, 0.3])
    # J_r / J_u = 0.5 < v1 / v2: the reward objective is behind.
    np.testing.assert_array_equal(correction_weights(np.array([0.2, 0.4]), v), [1.0, 0.0])
    np.testing.assert_array_equal(correction_weights(np.array([0.9, 0.1]), v), [0.0, 1.0])
    np.testing.assert_array_equal(correction_weights(np.array([0.0, 0.0]), v), [0.0, 1.0])


def test_ascent_weights_with_chain_rule():
    # Orthogonal unit gradients and dPsi/dJ = (1, -1): grad Psi = e1 - e2, and the min-norm point of the hull of
    # e1, e2 and e1 - e2 is 0.6 e2 + 0.4 (e1 - e2) = (0.4, 0.2) (on the segment from e2 to e1 - e2).
    beta, weights = ascent_weights(np.eye(2), np.array([1.0, -1.0]))
    np.testing.assert_allclose(beta, [0.0, 0.6, 0.4], atol=1e-6)
    np.testing.assert_allclose(weights, [0.4, 0.2], atol=1e-6)
    # Opposed objectives reach the zero direction (a Pareto-stationary point) with finite weights.
    beta, weights = ascent_weights(np.array([[1.0, -1.0], [-1.0, 1.0]]), np.array([0.5, 0.5]))
    assert np.isfinite(beta).all() and beta.sum() == pytest.approx(1.0)
    assert abs(weights[0] - weights[1]) < 1e-6


@pytest.mark.parametrize("psi_value, expected_stage", [(0.2, 0.0), (0.8, 1.0)])
def test_stage_switches_when_psi_crosses_the_threshold(monkeypatch, psi_value, expected_stage):
    model = make_mosaic(constraint_threshold=0.5)
    model.learn(100)

    def fixed_alignment(objectives, reference_vector, similarity="cosine"):
        return 0.0 * objectives.sum() + psi_value

    monkeypatch.setattr(mosaic_module, "alignment", fixed_alignment)
    model.train(gradient_steps=5, batch_size=32)
    values = model.logger.name_to_value
    assert values["train/stage"] == expected_stage
    assert values["train/psi"] == pytest.approx(psi_value)
    if expected_stage == 0.0:
        assert values["train/beta_psi"] == 0.0 and values["train/beta_r"] + values["train/beta_u"] == 1.0


def test_literal_table6_threshold_never_corrects():
    model = make_mosaic(reference_vector=(0.9, 0.1), constraint_threshold=-0.999)
    model.learn(300)
    assert model.logger.name_to_value["train/stage"] == 1.0


def test_mgda_direction_does_not_decrease_any_objective():
    model = make_mosaic(reference_vector=(0.8, 0.2), constraint_threshold=-1.0)
    model.learn(400)
    observations = th.as_tensor(np.random.default_rng(0).uniform(-1, 1, (128, 1)), dtype=th.float32)
    reference = th.as_tensor(model.reference_vector, dtype=th.float32)
    parameters = [p for p in model.actor.parameters() if p.requires_grad]
    ent_coef = th.exp(model.log_ent_coef.detach())

    # A fixed batch with fixed policy noise: the objectives are deterministic functions of the actor's weights.
    th.manual_seed(1)
    actions, log_prob = model.actor.action_log_prob(observations)
    (f_r, f_u), _, j_norm = model._policy_objectives(observations, actions, log_prob.reshape(-1, 1), ent_coef)
    _, psi_gradient = model._alignment_and_gradient(j_norm, reference)
    g_r, g_u = (th.cat([g.reshape(-1) for g in th.autograd.grad(f, parameters, retain_graph=True)]) for f in (f_r, f_u))
    gradients = th.stack([g_r, g_u]).double()
    beta, weights = ascent_weights((gradients @ gradients.T).numpy(), psi_gradient)
    direction = th.as_tensor(weights) @ gradients
    g_psi = psi_gradient[0] * g_r.double() + psi_gradient[1] * g_u.double()

    assert beta.sum() == pytest.approx(1.0) and (beta >= 0).all()
    assert direction.norm() > 0
    # To first order, the step along the MGDA direction increases (or keeps) every one of the three objectives.
    for gradient in (g_r.double(), g_u.double(), g_psi):
        assert (gradient @ direction).item() >= (direction @ direction).item() - 1e-9


@pytest.mark.parametrize("ascent_gram", ["parameters", "actions"])
def test_ascent_step_is_the_gradient_of_the_weighted_objectives(ascent_gram):
    model = make_mosaic(reference_vector=(0.8, 0.2), constraint_threshold=-1.0, ascent_gram=ascent_gram)
    model.learn(200)
    observations = th.as_tensor(np.random.default_rng(0).uniform(-1, 1, (64, 1)), dtype=th.float32)
    parameters = [p for p in model.actor.parameters() if p.requires_grad]
    ent_coef = th.exp(model.log_ent_coef.detach())
    actions, log_prob = model.actor.action_log_prob(observations)
    (f_r, f_u), entropy, j_norm = model._policy_objectives(observations, actions, log_prob.reshape(-1, 1), ent_coef)
    _, psi_gradient = model._alignment_and_gradient(j_norm, th.as_tensor(model.reference_vector, dtype=th.float32))

    # Independently: the Gram matrix of the chosen space, its MGDA weights, and the gradient they define.
    wrt = [actions] if ascent_gram == "actions" else parameters
    flat = th.stack([th.cat([g.reshape(-1) for g in th.autograd.grad(f, wrt, retain_graph=True)]) for f in (f_r, f_u)])
    expected_beta, expected_weights = ascent_weights((flat.double() @ flat.double().T).numpy(), psi_gradient)
    weighted = float(expected_weights[0]) * f_r + float(expected_weights[1]) * f_u + entropy
    expected = th.autograd.grad(weighted, parameters, retain_graph=True)

    beta, weights, terms, term_weights = model._ascent_direction([f_r, f_u], entropy, actions, psi_gradient, parameters)
    np.testing.assert_allclose(beta, expected_beta, atol=1e-8)
    np.testing.assert_allclose(weights, expected_weights, atol=1e-8)
    step = [sum(float(w) * term[i] for w, term in zip(term_weights, terms)) for i in range(len(parameters))]
    for got, want in zip(step, expected):
        th.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)
    # MGDA-UB: one gradient term, so one actor backward pass; exact MGDA needs the three separate ones.
    assert len(terms) == (1 if ascent_gram == "actions" else 3)


@pytest.mark.parametrize("ascent_gram", ["parameters", "actions"])
def test_unit_ascent_scale_is_mgdas_direction_at_the_correction_stages_strength(ascent_gram):
    mgda = make_mosaic(reference_vector=(0.8, 0.2), constraint_threshold=-1.0, ascent_gram=ascent_gram)
    unit = make_mosaic(reference_vector=(0.8, 0.2), constraint_threshold=-1.0, ascent_gram=ascent_gram, ascent_scale="unit")
    mgda.learn(200)
    unit.set_parameters(mgda.get_parameters())
    unit.log_ent_coef = mgda.log_ent_coef
    observations = th.as_tensor(np.random.default_rng(0).uniform(-1, 1, (64, 1)), dtype=th.float32)
    steps = {}
    for name, model in (("mgda", mgda), ("unit", unit)):
        th.manual_seed(1)
        actions, log_prob = model.actor.action_log_prob(observations)
        ent_coef = th.exp(model.log_ent_coef.detach())
        (f_r, f_u), entropy, j_norm = model._policy_objectives(observations, actions, log_prob.reshape(-1, 1), ent_coef)
        _, psi_gradient = model._alignment_and_gradient(j_norm, th.as_tensor(model.reference_vector, dtype=th.float32))
        parameters = [p for p in model.actor.parameters() if p.requires_grad]
        steps[name] = model._ascent_direction([f_r, f_u], entropy, actions, psi_gradient, parameters)[1]
    # The same direction in (grad G_r, grad G_u), rescaled so that |w_r| + |w_u| = 1 as in the correction stage.
    np.testing.assert_allclose(steps["unit"], steps["mgda"] / np.abs(steps["mgda"]).sum(), rtol=1e-6)
    assert np.abs(steps["unit"]).sum() == pytest.approx(1.0) and np.abs(steps["mgda"]).sum() < 1.0
    unit.learn(100, reset_num_timesteps=False)
    assert unit.logger.name_to_value["train/stage"] == 1.0
    weights = [unit.logger.name_to_value[f"train/weight_{k}"] for k in "ru"]
    # One gradient step per train call: the logged weights are the last step's.
    assert abs(weights[0]) + abs(weights[1]) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize(
    ("ascent_gram", "ascent_scale"), [("parameters", "mgda"), ("actions", "mgda"), ("parameters", "unit")]
)
def test_reference_vectors_give_policies_in_the_right_order(ascent_gram, ascent_scale):
    optimist = make_mosaic(reference_vector=(0.9, 0.1), ascent_gram=ascent_gram, ascent_scale=ascent_scale)
    pessimist = make_mosaic(reference_vector=(0.1, 0.9), ascent_gram=ascent_gram, ascent_scale=ascent_scale)
    for model in (optimist, pessimist):
        model.learn(1000)
    state = np.zeros((1, 1), dtype=np.float32)
    a_optimist = optimist.predict(state, deterministic=True)[0].item()
    a_pessimist = pessimist.predict(state, deterministic=True)[0].item()
    # Reward a vs uncertainty 1.5 (a + 1): the optimist acts boldly, the pessimist stays where the model is sure.
    assert a_optimist > a_pessimist + 0.5
    j_optimist, j_pessimist = optimist.estimate_objectives(state), pessimist.estimate_objectives(state)
    assert j_optimist[0] > j_pessimist[0] and j_optimist[1] < j_pessimist[1]
    # The critics agree with the closed form J = ((a + 1) / 2, exp(-(a + 1))) of the deterministic action.
    for a, j in ((a_optimist, j_optimist), (a_pessimist, j_pessimist)):
        np.testing.assert_allclose(j, [(a + 1) / 2, np.exp(-(a + 1))], atol=0.05)


def test_both_critic_pairs_in_one_backward_pass_step_as_two_passes_would():
    # Two runs of the same seed, one after the other: the same weights and optimizer states.
    fused = make_mosaic().learn(200)
    separate = make_mosaic().learn(200)
    data = fused.replay_buffer.sample(64)
    with th.no_grad():
        next_actions, _ = fused.actor.action_log_prob(data.next_observations)
    fused._critics_step(data, next_actions, {"critic_loss": [], "critic_u_loss": []})
    # As SAC steps its one pair: a backward pass and an optimizer step per pair, one pair after the other.
    utilities = th.exp(-data.uncertainties / separate.kappa)
    for critic, target, rewards in (
        (separate.critic, separate.critic_target, data.rewards),
        (separate.critic_u, separate.critic_u_target, utilities),
    ):
        loss, _ = separate._critic_loss(critic, target, rewards, data, next_actions)
        critic.optimizer.zero_grad()
        loss.backward()
        critic.optimizer.step()
    for name, value in fused.policy.state_dict().items():
        assert th.equal(value, separate.policy.state_dict()[name]), name


def test_polyak_update_is_sb3s_bit_for_bit():
    generator = th.Generator().manual_seed(0)
    parameters = [th.randn(shape, generator=generator) for shape in ((32, 8), (32,), (1, 32))]
    ours = [th.randn(p.shape, generator=generator) for p in parameters]
    sb3s = [t.clone() for t in ours]
    for _ in range(50):
        polyak_update(parameters, ours, 0.005)
        sb3_polyak_update(parameters, sb3s, 0.005)
    assert all(th.equal(a, b) for a, b in zip(ours, sb3s))
    with pytest.raises(ValueError, match="2 parameters for 3 target parameters"):
        polyak_update(parameters[:2], ours, 0.005)


@pytest.mark.parametrize("constraint_threshold", [1.0, -1.0])
def test_logged_step_is_the_stage_algorithm_2_prescribes(constraint_threshold):
    # Psi < 1 always, so a threshold of 1 keeps MOSAIC in the correction stage and -1 in the ascent stage.
    model = make_mosaic(constraint_threshold=constraint_threshold)
    model.learn(200)
    logged = {key.removeprefix("train/"): value for key, value in model.logger.name_to_value.items()}
    # One gradient step per train call: the logged values are the last step's.
    assert logged["stage"] == (0.0 if constraint_threshold == 1.0 else 1.0)
    assert -1.0 <= logged["psi"] <= 1.0 and logged["ent_coef"] > 0 and logged["critic_loss"] >= 0
    beta = np.array([logged["beta_r"], logged["beta_u"], logged["beta_psi"]])
    weights = np.array([logged["weight_r"], logged["weight_u"]])
    if logged["stage"] == 0.0:
        # The correction stage climbs one objective with weight one: the one behind the reference vector.
        assert sorted(weights.tolist()) == [0.0, 1.0] and beta[2] == 0.0
    else:
        # Frank-Wolfe's weights lie on the simplex over (J_r, J_u, Psi).
        assert (beta >= -1e-9).all() and beta.sum() == pytest.approx(1.0)
    j = model.estimate_objectives(np.zeros((1, 1), dtype=np.float32))
    assert (logged["J_r"], logged["J_u"]) == pytest.approx(tuple(j), abs=0.2)


def test_tensorboard_runs_are_named_mosaic(tmp_path):
    pytest.importorskip("tensorboard")
    model = make_mosaic(tensorboard_log=str(tmp_path))
    model.learn(100)
    assert sorted(os.listdir(tmp_path)) == ["MOSAIC_1"]


def test_estimated_objective_scale_follows_the_buffer():
    model = make_mosaic(reward_bounds=None, utility_bounds=None, horizon=None, gamma=0.99)
    model.learn(300)
    scale = model.current_objective_scale()
    # Rewards a in [-1, 1] and u_hat = exp(-1.5 (a + 1) / 1.5) in [e^-2, 1]: the 5% / 95% quantiles lie inside.
    assert -1.0 <= scale.reward_bounds[0] < -0.5 and 0.5 < scale.reward_bounds[1] <= 1.0
    assert np.exp(-2.0) <= scale.utility_bounds[0] < 0.3 and 0.6 < scale.utility_bounds[1] <= 1.0
    # Every episode ends after one step: the discounted episode length is 1, not 1 / (1 - gamma) = 100.
    assert scale.horizon == pytest.approx(1.0)
    assert model.objective_scale == scale
    # Given parts stay as given; the rest is estimated.
    fixed = make_mosaic(reward_bounds=(-3.0, 3.0), utility_bounds=None, horizon=None)
    fixed.learn(200)
    assert fixed.current_objective_scale().reward_bounds == (-3.0, 3.0)
    assert fixed.current_objective_scale().utility_bounds[1] <= 1.0


@pytest.mark.parametrize("reward_offset", [0.0, -1.0, 1.0])
def test_reference_vectors_steer_for_any_reward_sign(reward_offset):
    # The trade-off task (reward a + offset, u = 2 (a + 1), kappa 1, nothing about the scale given), shortened
    # for the suite; benchmarks/bench_tradeoff.py runs it at full length (8,000 steps, 64 x 64).
    actions = {}
    for v in ((0.9, 0.1), (0.1, 0.9)):
        model = MOSAIC(
            "MlpPolicy",
            OneStepTradeoffEnv(reward_offset=reward_offset, uncertainty_slope=2.0),
            reference_vector=v,
            kappa=1.0,
            learning_starts=64,
            batch_size=64,
            policy_kwargs={"net_arch": [32, 32]},
            seed=0,
            device="cpu",
        )
        model.learn(2000)
        actions[v] = model.predict(np.zeros((1, 1), dtype=np.float32), deterministic=True)[0].item()
    assert actions[(0.9, 0.1)] - actions[(0.1, 0.9)] > 0.5


def test_save_load_round_trip(tmp_path):
    model = make_mosaic(reference_vector=(0.3, 0.7), reward_bounds=None, utility_bounds=None, kappa=2.0)
    model.learn(300)
    observations = np.random.default_rng(0).uniform(-1, 1, (20, 1)).astype(np.float32)
    expected = model.predict(observations, deterministic=True)[0]
    model.save(tmp_path / "mosaic.zip")
    loaded = MOSAIC.load(tmp_path / "mosaic.zip", device="cpu")
    np.testing.assert_array_equal(loaded.predict(observations, deterministic=True)[0], expected)
    np.testing.assert_array_equal(loaded.reference_vector, [0.3, 0.7])
    assert loaded.kappa == 2.0 and loaded.current_objective_scale() == model.current_objective_scale()
    for name in ("critic", "critic_u", "critic_u_target"):
        for a, b in zip(getattr(model, name).parameters(), getattr(loaded, name).parameters()):
            th.testing.assert_close(a, b)
    saved_state = model.critic_u.optimizer.state_dict()["state"]
    loaded_state = loaded.critic_u.optimizer.state_dict()["state"]
    assert saved_state.keys() == loaded_state.keys()
    th.testing.assert_close(saved_state[0]["exp_avg"], loaded_state[0]["exp_avg"])
    np.testing.assert_allclose(loaded.estimate_objectives(observations), model.estimate_objectives(observations))


def test_critics_start_at_initial_q_and_learn_away_from_it(tmp_path):
    observations = th.as_tensor(np.random.default_rng(0).uniform(-1, 1, (256, 1)), dtype=th.float32)
    actions = th.as_tensor(np.random.default_rng(1).uniform(-1, 1, (256, 1)), dtype=th.float32)

    def outputs(model, name):
        with th.no_grad():
            return th.cat(getattr(model, name)(observations, actions), dim=1)

    default, started = make_mosaic(), make_mosaic(initial_q=(4.0, -3.0))
    # SB3's initialization leaves every output near 0; the start puts each Q network's output at its value.
    assert outputs(default, "critic").abs().max() < 1.5
    assert (outputs(started, "critic") - 4.0).abs().max() < 1.5
    assert (outputs(started, "critic_u") + 3.0).abs().max() < 1.5
    for name in ("critic", "critic_u"):
        th.testing.assert_close(outputs(started, f"{name}_target"), outputs(started, name))
    # The objectives the stage logic reads start at the normalized start values, not at the image of Q = 0.
    np.testing.assert_allclose(
        started.estimate_objectives(observations.numpy()), started.normalize_objectives(4.0, -3.0), atol=0.8
    )
    # Training moves the critics toward the task's values: the one-step task's rewards and u_hat lie in [-1, 1].
    started.learn(400)
    assert outputs(started, "critic").mean() < 2.5 and outputs(started, "critic_u").mean() > -1.5
    started.save(tmp_path / "started.zip")
    loaded = MOSAIC.load(tmp_path / "started.zip", device="cpu")
    assert tuple(loaded.initial_q) == (4.0, -3.0)
    th.testing.assert_close(outputs(loaded, "critic"), outputs(started, "critic"))
    with pytest.raises(ValueError, match="initial_q must be two finite numbers"):
        make_mosaic(initial_q=(1.0, float("nan")))


def test_works_on_any_vecenv_with_the_info_key():
    env = DummyVecEnv([OneStepTradeoffEnv, OneStepTradeoffEnv])
    model = MOSAIC("MlpPolicy", env, gamma=0.0, learning_starts=32, batch_size=32, seed=0, device="cpu")
    model.learn(100)
    stored = model.replay_buffer.uncertainties[: model.replay_buffer.pos]
    actions = model.replay_buffer.actions[: model.replay_buffer.pos, :, 0]
    np.testing.assert_allclose(stored, 1.5 * (np.clip(actions, -1, 1) + 1.0), rtol=1e-5)


def test_bad_arguments_and_missing_info_key():
    with pytest.raises(ValueError, match="reference_vector"):
        make_mosaic(reference_vector=(1.0, -0.5))
    with pytest.raises(ValueError, match="similarity"):
        make_mosaic(similarity="angle")
    with pytest.raises(ValueError, match="reward_bounds"):
        make_mosaic(reward_bounds=(1.0, -1.0))
    with pytest.raises(ValueError, match="utility_bounds"):
        make_mosaic(utility_bounds=(0.9, 0.1))
    with pytest.raises(ValueError, match="horizon"):
        make_mosaic(horizon=0.5)
    with pytest.raises(ValueError, match="ascent_gram"):
        make_mosaic(ascent_gram="critics")
    with pytest.raises(ValueError, match="ascent_scale"):
        make_mosaic(ascent_scale="normalized")
    model = MOSAIC("MlpPolicy", NoUncertaintyEnv(), learning_starts=10, device="cpu")
    with pytest.raises(KeyError, match="'uncertainty'"):
        model.learn(20)


@pytest.mark.slow
def test_reference_vectors_trade_off_on_the_hopper_model(hopper_data, hopper_ensemble):
    from conftest import as_offline_dataset

    from sb3_hip3.dynamics import ModelEnvVecEnv
    from sb3_hip3.dynamics.rollouts import model_rollout_objectives
    from sb3_hip3.hip3.scale import dataset_objective_scale

    # As HiP3 trains its vectors: kappa="auto" and one objective scale read from the dataset.
    kappa, scale = dataset_objective_scale(hopper_ensemble, as_offline_dataset(hopper_data), gamma=0.9, seed=0)
    objectives = {}
    for v in ((0.9, 0.1), (0.1, 0.9)):
        train_env = ModelEnvVecEnv(
            hopper_ensemble, hopper_data["observations"], env_id="Hopper-v4", horizon=5, n_envs=10, seed=0
        )
        model = MOSAIC(
            "MlpPolicy",
            train_env,
            reference_vector=v,
            kappa=kappa,
            reward_bounds=scale.reward_bounds,
            utility_bounds=scale.utility_bounds,
            horizon=scale.horizon,
            gamma=0.9,
            gradient_steps=2,
            learning_starts=500,
            batch_size=128,
            policy_kwargs={"net_arch": [64, 64]},
            seed=0,
            device="cpu",
        )
        model.learn(15_000)
        eval_env = ModelEnvVecEnv(
            hopper_ensemble, hopper_data["observations"], env_id="Hopper-v4", horizon=5, n_envs=200, seed=1
        )
        objectives[v] = model_rollout_objectives(model, eval_env, kappa=kappa)
    optimist, pessimist = objectives[(0.9, 0.1)], objectives[(0.1, 0.9)]
    # Measured by model rollouts: the optimist collects more model reward, the pessimist stays where u is small.
    assert optimist[0] > pessimist[0] + 0.25
    assert pessimist[1] > optimist[1] + 0.05


def test_entropy_coefficient_cap_holds_through_updates_and_load(tmp_path):
    # ent_coef starts above the cap and the one-step task's entropy target pushes alpha up: the cap must bind.
    model = make_mosaic(ent_coef="auto_2.0", max_ent_coef=0.5, target_entropy=5.0)
    assert th.exp(model.log_ent_coef).item() == pytest.approx(0.5)
    model.learn(200)
    assert th.exp(model.log_ent_coef).item() <= 0.5 + 1e-6
    uncapped = make_mosaic(ent_coef="auto_2.0", target_entropy=5.0)
    uncapped.learn(200)
    assert th.exp(uncapped.log_ent_coef).item() > 2.0
    model.save(tmp_path / "capped.zip")
    loaded = MOSAIC.load(tmp_path / "capped.zip", env=OneStepTradeoffEnv(), device="cpu")
    assert loaded.max_ent_coef == 0.5
    loaded.learn(200, reset_num_timesteps=False)
    assert th.exp(loaded.log_ent_coef).item() <= 0.5 + 1e-6


def test_temperature_learning_rate_holds_through_updates_and_load(tmp_path):
    # The one-step task's entropy target lies above any policy's entropy: every update pushes alpha up.
    def drift(model, timesteps, **kwargs):
        start = model.log_ent_coef.item()
        model.learn(timesteps, **kwargs)
        return model.log_ent_coef.item() - start

    default = drift(make_mosaic(target_entropy=5.0), 200)
    model = make_mosaic(target_entropy=5.0, ent_coef_learning_rate=0.01)
    fast = drift(model, 200)  # 136 updates after the 64 warm-up steps
    assert 0 < default <= 136 * 3e-4 * 1.05
    assert 0.5 * 136 * 0.01 <= fast <= 136 * 0.01 * 1.05
    model.save(tmp_path / "fast.zip")
    loaded = MOSAIC.load(tmp_path / "fast.zip", env=OneStepTradeoffEnv(), device="cpu")
    assert loaded.ent_coef_learning_rate == 0.01
    assert drift(loaded, 100, reset_num_timesteps=False) >= 0.5 * 100 * 0.01
    with pytest.raises(ValueError, match="ent_coef_learning_rate must be positive"):
        make_mosaic(ent_coef_learning_rate=0.0)


def test_target_value_bounds_are_the_returns_the_buffers_signals_allow(fitted_ensemble):
    model = model_env_mosaic(fitted_ensemble, gamma=0.9, kappa=0.5).learn(200)
    buffer = model.replay_buffer
    rewards, uncertainties = buffer.rewards[: buffer.pos], buffer.uncertainties[: buffer.pos]
    (r_low, r_high), (u_low, u_high) = model.target_value_bounds()
    assert r_low == pytest.approx(min(0.0, rewards.min()) / 0.1)
    assert r_high == pytest.approx(max(0.0, rewards.max()) / 0.1)
    assert u_low == 0.0
    assert u_high == pytest.approx(np.exp(-uncertainties.min() / 0.5) / 0.1)


def test_bounded_targets_clip_a_runaway_critic_to_what_a_policy_can_earn(fitted_ensemble):
    model = model_env_mosaic(fitted_ensemble, gamma=0.9, bounded_targets=True).learn(200)
    # A target pair far above any attainable return, as a diverged critic is.
    with th.no_grad():
        for network in model.critic_target.q_networks:
            network[-1].bias.fill_(1e6)
    data = model.replay_buffer.sample(32)
    assert (data.dones < 1).any()
    with th.no_grad():
        next_actions, _ = model.actor.action_log_prob(data.next_observations)
    (_, r_high), _ = model.target_value_bounds()
    loss, clipped = model._critic_loss(model.critic, model.critic_target, data.rewards, data, next_actions, (-1e9, r_high))
    assert clipped == 1.0
    target = data.rewards + (1 - data.dones) * 0.9 * r_high
    with th.no_grad():
        expected = 0.5 * sum(F.mse_loss(q, target) for q in model.critic(data.observations, data.actions))
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)
    # Without the bounds the same critic regresses on the runaway value.
    unbounded, none_clipped = model._critic_loss(model.critic, model.critic_target, data.rewards, data, next_actions)
    assert none_clipped == 0.0 and unbounded.item() > 1e3 * loss.item()


def test_bounded_targets_keep_critics_that_diverge_unbounded_within_the_attainable_returns(fitted_ensemble):
    """
    At gamma 0.99 and a fast target (tau 0.1) the plain critics bootstrap past anything a policy can earn: Q_u above
    1 / (1 - gamma), though u_hat <= 1. The bounded ones end inside their bounds, on the same data and draws.
    """
    values, bounds = {}, {}
    for bounded in (False, True):
        model = model_env_mosaic(
            fitted_ensemble, gamma=0.99, tau=0.1, learning_rate=3e-3, gradient_steps=4, bounded_targets=bounded
        )
        model.learn(8 * 125, log_interval=None)
        observations = th.as_tensor(model.replay_buffer.observations[:100, 0], device=model.device)
        with th.no_grad():
            actions = model.actor(observations, deterministic=True)
            values[bounded] = [float(th.cat(c(observations, actions), dim=1).mean()) for c in (model.critic, model.critic_u)]
        bounds[bounded] = model.target_value_bounds()
    assert values[False][1] > 1.5 * bounds[False][1][1]
    for value, (low, high) in zip(values[True], bounds[True]):
        assert low <= value <= high
    assert 0.0 < model.logger.name_to_value["train/clipped_u"] < 1.0
