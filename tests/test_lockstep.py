import numpy as np
import pytest
import torch as th
from conftest import make_mosaic, model_env_mosaic, synthetic_transitions

from sb3_hip3.dynamics.model_env import ModelEnvVecEnv, step_model_envs
from sb3_hip3.envs.tradeoff import OneStepTradeoffEnv
from sb3_hip3.mosaic import MOSAIC
from sb3_hip3.mosaic.lockstep import LockstepMOSAIC


def state(model: MOSAIC) -> dict[str, th.Tensor]:
    """Everything a gradient step changes: weights, targets, temperature and every Adam moment."""
    tensors = {f"policy.{k}": v for k, v in model.policy.state_dict().items()}
    tensors["log_ent_coef"] = model.log_ent_coef.detach()
    for name in ("actor", "critic", "critic_u"):
        optimizer = getattr(model, name).optimizer
        for j, parameter in enumerate(p for group in optimizer.param_groups for p in group["params"]):
            for key, value in optimizer.state[parameter].items():
                tensors[f"{name}.optimizer.{j}.{key}"] = value
    return tensors


def assert_same_state(got: MOSAIC, want: MOSAIC, atol: float = 1e-6) -> None:
    got_state, want_state = state(got), state(want)
    assert got_state.keys() == want_state.keys()
    for name, value in want_state.items():
        th.testing.assert_close(got_state[name], value, rtol=1e-5, atol=atol, msg=name)


def train_alone_and_in_a_lockstep_of_one(alone: MOSAIC, lockstep: MOSAIC, gradient_steps: int) -> None:
    """``gradient_steps`` updates of ``alone`` by MOSAIC's own ``train`` and of ``lockstep`` by a lockstep of one."""
    # The same draws in the same order: batch indices from NumPy, then the policy's and the next actions' noise.
    np.random.seed(3)
    th.manual_seed(3)
    alone.train(gradient_steps=gradient_steps, batch_size=alone.batch_size)
    np.random.seed(3)
    th.manual_seed(3)
    trainer = LockstepMOSAIC([lockstep])
    trainer.train(gradient_steps)
    trainer.write_to_learners()


@pytest.mark.parametrize(
    "kwargs",
    [
        {"constraint_threshold": -1.0},
        {"constraint_threshold": -1.0, "ascent_gram": "actions"},
        {"constraint_threshold": -1.0, "ascent_scale": "unit"},
        {"constraint_threshold": 1.01},
        {"reference_vector": (0.9, 0.1), "max_ent_coef": 0.05},
        {"reference_vector": (0.9, 0.1), "ent_coef_learning_rate": 0.01},
    ],
)
def test_a_learner_alone_steps_as_mosaic_does(kwargs):
    alone = make_mosaic(**kwargs).learn(200)
    lockstep = make_mosaic(**kwargs).learn(200)
    train_alone_and_in_a_lockstep_of_one(alone, lockstep, 30)
    assert_same_state(lockstep, alone)
    assert lockstep._n_updates == alone._n_updates
    assert lockstep.logger.name_to_value["train/stage"] == pytest.approx(alone.logger.name_to_value["train/stage"])


def test_a_learner_alone_clips_its_targets_as_mosaic_does(fitted_ensemble):
    """Bounded targets on episodes that bootstrap, with a target pair far above the bounds, so that every value clips."""
    models = []
    for _ in range(2):
        model = model_env_mosaic(fitted_ensemble, gamma=0.99, bounded_targets=True).learn(200)
        with th.no_grad():
            for network in model.critic_u_target.q_networks:
                network[-1].bias.fill_(1e4)
        models.append(model)
    alone, lockstep = models
    train_alone_and_in_a_lockstep_of_one(alone, lockstep, 30)
    assert_same_state(lockstep, alone, atol=1e-5)
    for key in ("train/clipped_r", "train/clipped_u", "train/critic_u_loss"):
        assert lockstep.logger.name_to_value[key] == pytest.approx(alone.logger.name_to_value[key], rel=1e-5), key
    assert alone.logger.name_to_value["train/clipped_u"] > 0.5


def test_lockstep_learners_must_share_bounded_targets():
    with pytest.raises(ValueError, match="bounded_targets"):
        LockstepMOSAIC([make_mosaic(), make_mosaic(bounded_targets=True)])


@pytest.mark.parametrize("ascent_gram", ["parameters", "actions"])
def test_learners_in_lockstep_step_as_each_would_alone(monkeypatch, ascent_gram):
    """Two learners in other stages share one network and step exactly as each does in a lockstep of its own."""
    settings = [
        {"reference_vector": (0.9, 0.1), "ascent_gram": ascent_gram},
        {"reference_vector": (0.2, 0.8), "constraint_threshold": -1.0, "ascent_gram": ascent_gram},
    ]
    batches = []
    for kwargs in settings:
        model = make_mosaic(**kwargs).learn(200)
        batches.append([model.replay_buffer.sample(64) for _ in range(5)])

    def learners():
        models = [make_mosaic(**kwargs).learn(200) for kwargs in settings]
        for model, draws in zip(models, batches):
            iterator = iter(draws)
            model.replay_buffer.sample = lambda *args, _it=iterator, **kw: next(_it)
        return models

    # No exploration noise, so that the draws cannot differ with the number of learners.
    monkeypatch.setattr(LockstepMOSAIC, "_standard_normal", lambda self, shape: th.zeros(shape))
    together = learners()
    trainer = LockstepMOSAIC(together)
    trainer.train(5)
    trainer.write_to_learners()
    stages = [model.logger.name_to_value["train/stage"] for model in together]
    assert stages[0] != stages[1]
    for i, model in enumerate(learners()):
        single = LockstepMOSAIC([model])
        single.train(5)
        single.write_to_learners()
        assert_same_state(together[i], model, atol=1e-7)


def test_learn_saves_each_learner_as_a_mosaic_that_acts_and_trains_on(tmp_path):
    learners = [make_mosaic(reference_vector=v) for v in ((0.9, 0.1), (0.1, 0.9))]
    LockstepMOSAIC(learners).learn(600)
    assert all(learner.num_timesteps == 600 and learner._n_updates == 600 - 64 for learner in learners)
    observations = np.random.default_rng(0).uniform(-1, 1, (16, 1)).astype(np.float32)
    # The pessimistic vector's policy acts lower (its u_hat falls with the action) than the optimistic one's.
    means = [learner.predict(observations, deterministic=True)[0].mean() for learner in learners]
    assert means[0] > means[1]
    for i, learner in enumerate(learners):
        learner.save(tmp_path / f"learner{i}.zip")
        loaded = MOSAIC.load(tmp_path / f"learner{i}.zip", env=OneStepTradeoffEnv())
        np.testing.assert_array_equal(
            loaded.predict(observations, deterministic=True)[0], learner.predict(observations, deterministic=True)[0]
        )
        loaded.learn(100, reset_num_timesteps=False)
    # Back in a lockstep after training alone: the Adam states the learners hold are what it starts from.
    LockstepMOSAIC(learners).learn(100, reset_num_timesteps=False)
    assert all(learner.num_timesteps == 700 for learner in learners)


def test_batched_rollouts_collect_the_steps_of_learner_by_learner_rollouts(fitted_ensemble):
    """One actor pass and one model pass per step for all learners; the same draws, so the same transitions."""
    start_states = synthetic_transitions(100, seed=3)["observations"]
    joint_steps = []

    def counted_step(envs, actions):
        joint_steps.append(len(envs))
        return step_model_envs(envs, actions)

    runs = []
    for step_envs in (None, counted_step):
        learners = [
            MOSAIC(
                "MlpPolicy",
                ModelEnvVecEnv(fitted_ensemble, start_states, env_id=None, horizon=5, n_envs=8, seed=i),
                reference_vector=vector,
                learning_starts=40,
                batch_size=32,
                policy_kwargs={"net_arch": [32, 32]},
                seed=i,
                device="cpu",
            )
            for i, vector in enumerate(((0.9, 0.1), (0.1, 0.9)))
        ]
        LockstepMOSAIC(learners, step_envs=step_envs).learn(8 * 25)
        runs.append(learners)
    # Five warm-up steps of random actions each learner takes alone, then twenty steps together.
    assert joint_steps == [2] * 20
    for alone, together in zip(*runs):
        assert together.num_timesteps == alone.num_timesteps == 200
        for name in ("observations", "actions", "rewards", "next_observations", "dones", "uncertainties"):
            np.testing.assert_allclose(
                getattr(together.replay_buffer, name)[:25], getattr(alone.replay_buffer, name)[:25], atol=1e-5, err_msg=name
            )
        assert_same_state(together, alone, atol=1e-5)
        # SB3's own action sampling is back on the learner.
        assert "_sample_action" not in vars(together)


def test_learners_that_cannot_share_a_network_are_refused():
    with pytest.raises(ValueError, match="batch_size"):
        LockstepMOSAIC([make_mosaic(), make_mosaic(batch_size=32)])
    with pytest.raises(ValueError, match="other shapes"):
        LockstepMOSAIC([make_mosaic(), make_mosaic(policy_kwargs={"net_arch": [16, 16]})])
    with pytest.raises(ValueError, match="Adam with the same optimizer_kwargs"):
        LockstepMOSAIC([make_mosaic(), make_mosaic(policy_kwargs={"net_arch": [32, 32], "optimizer_class": th.optim.SGD})])
    with pytest.raises(ValueError, match="temperature"):
        LockstepMOSAIC([make_mosaic(), make_mosaic(ent_coef=0.1)])
    with pytest.raises(ValueError, match="ent_coef_learning_rate"):
        LockstepMOSAIC([make_mosaic(), make_mosaic(ent_coef_learning_rate=0.01)])
    trained = make_mosaic().learn(100)
    with pytest.raises(ValueError, match="different optimizer steps"):
        LockstepMOSAIC([make_mosaic(), trained])
    with pytest.raises(ValueError, match="at least one"):
        LockstepMOSAIC([])
