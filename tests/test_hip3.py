import inspect
import io
import json
import os
import zipfile
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import torch
from conftest import TINY_HIP3, as_offline_dataset, hopper_random_transitions
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_hip3.baselines import LinearScalarizationPool
from sb3_hip3.common.bandits import LinUCB, PolicyExpansionBandit, make_bandit
from sb3_hip3.common.evaluation import SWITCH_STEPS
from sb3_hip3.common.pareto import non_dominated_mask
from sb3_hip3.dynamics import ProbabilisticEnsemble
from sb3_hip3.hip3 import HiP3, ParetoPool
from sb3_hip3.hip3 import hip3 as hip3_module
from sb3_hip3.hip3 import offline as offline_module
from sb3_hip3.hip3.finetune import (
    BehaviourAnchor,
    ConservativePenalty,
    EpisodeStart,
    HeldChoice,
    HierarchicalSAC,
    UncertaintyBrake,
    held_choice_returns,
)
from sb3_hip3.hip3.fqe import fitted_q_evaluation
from sb3_hip3.hip3.offline import ActorAverage, read_progress
from sb3_hip3.mosaic import MOSAIC
from sb3_hip3.mosaic.lockstep import LockstepMOSAIC


@pytest.fixture(scope="module")
def hopper_dataset():
    return as_offline_dataset(hopper_random_transitions(2000, seed=0))


@pytest.fixture(scope="module")
def offline_hip3(tmp_path_factory, hopper_dataset):
    run_dir = str(tmp_path_factory.mktemp("hip3"))
    return HiP3("Hopper-v4", run_dir=run_dir, **TINY_HIP3).learn_offline(hopper_dataset)


class CountingWrapper(gym.Wrapper):
    """Counts every real step taken in the wrapped env."""

    steps = 0

    def step(self, action):
        CountingWrapper.steps += 1
        return super().step(action)


def test_offline_stage_fills_a_pool_of_snapshots(offline_hip3):
    pool = offline_hip3.pool
    # 2 reference vectors x (1 block toward v+ and 1 toward v-) = 4 snapshots, all kept (n_offline_policies = 4).
    assert len(pool) == 4
    assert pool.objectives.shape == (4, 2) and np.isfinite(pool.objectives).all()
    assert {entry.info["phase"] for entry in pool} == {"plus", "minus"}
    assert {entry.info["reference_index"] for entry in pool} == {0, 1}
    # Each snapshot remembers the neighbour vector it was trained toward: v+ rotates v by +epsilon on the simplex.
    plus = next(entry for entry in pool if entry.name == "ref0-plus-0")
    np.testing.assert_allclose(plus.reference_vector, [0.95, 0.05], atol=1e-6)
    assert os.path.exists(os.path.join(offline_hip3.run_dir, "pool.zip"))


def test_top_k_of_the_pool_is_the_first_front_first(offline_hip3):
    pool = offline_hip3.pool
    front = set(np.flatnonzero(non_dominated_mask(pool.objectives)).tolist())
    best = pool.top_k(len(front))
    assert {pool.names.index(name) for name in best.names} == front
    with pytest.raises(ValueError, match="top 5 policies from a pool of 4"):
        pool.top_k(5)


def test_pool_zip_round_trip_gives_the_same_actions(offline_hip3, tmp_path, hopper_dataset):
    path = tmp_path / "pool.zip"
    offline_hip3.pool.save(path)
    loaded = ParetoPool.load(path)
    assert loaded.names == offline_hip3.pool.names
    np.testing.assert_array_equal(loaded.objectives, offline_hip3.pool.objectives)
    observations = hopper_dataset.observations[:16]
    for original, copy in zip(offline_hip3.pool, loaded):
        expected = original.load_model("cpu").predict(observations, deterministic=True)[0]
        np.testing.assert_array_equal(copy.load_model("cpu").predict(observations, deterministic=True)[0], expected)
        assert isinstance(copy.load_model("cpu"), MOSAIC)


def test_a_pool_built_from_models_acts_as_they_do_after_a_round_trip(offline_hip3, tmp_path, hopper_dataset):
    models = [entry.load_model("cpu") for entry in offline_hip3.pool.entries[:2]]
    pool = ParetoPool()
    for step, (model, objectives) in enumerate(zip(models, [(0.2, 0.9), (0.7, 0.4)])):
        pool.add(model, objectives, reference_vector=objectives, step=step, info={"source": "test"})
    path = tmp_path / "built.zip"
    pool.save(path)
    loaded = ParetoPool.load(path)
    assert loaded.names == ["policy-0", "policy-1"] and loaded.non_dominated() == [0, 1]
    observations = hopper_dataset.observations[:16]
    for model, entry in zip(models, loaded):
        expected = model.predict(observations, deterministic=True)[0]
        np.testing.assert_array_equal(entry.load_model("cpu").predict(observations, deterministic=True)[0], expected)
        assert entry.info == {"source": "test"}
    with pytest.raises(ValueError, match="two finite objectives"):
        pool.add(models[0], (0.1, float("nan")), reference_vector=(0.5, 0.5), step=2)


def test_corrupted_pool_zip_is_a_clear_error(offline_hip3, tmp_path):
    path = tmp_path / "pool.zip"
    offline_hip3.pool.save(path)
    data = bytearray(path.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = b"\0" * 64
    broken = tmp_path / "broken.zip"
    broken.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="not a readable ParetoPool zip"):
        ParetoPool.load(broken)
    (tmp_path / "garbage.zip").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="not a readable ParetoPool zip"):
        ParetoPool.load(tmp_path / "garbage.zip")
    with pytest.raises(FileNotFoundError):
        ParetoPool.load(tmp_path / "missing.zip")


def test_an_actor_average_follows_every_optimizer_step_and_lends_its_weights_only_inside_its_block():
    actor = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8]}, seed=0).actor
    start = [p.detach().clone() for p in actor.parameters()]
    average = ActorAverage(actor, rate=0.25)
    for _ in range(2):
        actor.optimizer.zero_grad()
        actor(torch.ones(4, 3), deterministic=True).square().sum().backward()
        actor.optimizer.step()
    # The same two steps on a twin, the average replayed by hand: bar <- 0.75 bar + 0.25 theta after each.
    twin = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8]}, seed=0).actor
    expected = [s.clone() for s in start]
    for _ in range(2):
        twin.optimizer.zero_grad()
        twin(torch.ones(4, 3), deterministic=True).square().sum().backward()
        twin.optimizer.step()
        expected = [0.75 * e + 0.25 * p.detach() for e, p in zip(expected, twin.parameters())]
    for got, want in zip(average.average, expected):
        torch.testing.assert_close(got, want)
    own = [p.detach().clone() for p in actor.parameters()]
    assert any(not torch.equal(a, b) for a, b in zip(own, average.average))
    with average.in_place():
        for parameter, want in zip(actor.parameters(), expected):
            torch.testing.assert_close(parameter.detach(), want)
    for parameter, weights in zip(actor.parameters(), own):
        assert torch.equal(parameter.detach(), weights)
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="rate"):
            ActorAverage(actor, rate=bad)


def test_averaged_snapshots_hold_the_average_and_training_goes_on_from_the_last_weights(tmp_path, hopper_dataset):
    # A rate this small keeps the average at the weights the job started from: both snapshots of a vector hold
    # (nearly) the same actor, far from the weights its training reached.
    hip3 = HiP3("Hopper-v4", run_dir=str(tmp_path), snapshot_averaging=1e-9, **TINY_HIP3).learn_offline(hopper_dataset)
    for job in range(TINY_HIP3["n_reference_vectors"]):
        folder = tmp_path / "offline" / f"ref{job}"
        snapshots = folder / "snapshots"
        plus, minus = (MOSAIC.load(snapshots / f"ref{job}-{side}-0.zip", device="cpu") for side in ("plus", "minus"))
        last = MOSAIC.load(folder / read_progress(str(folder))["checkpoint"], device="cpu")
        for a, b, trained in zip(plus.actor.parameters(), minus.actor.parameters(), last.actor.parameters()):
            torch.testing.assert_close(a, b, atol=1e-5, rtol=0)
            assert (trained - a).abs().max() > 1e-3
    assert len(hip3.pool) == TINY_HIP3["n_offline_policies"]
    with pytest.raises(ValueError, match="snapshot_averaging"):
        HiP3("Hopper-v4", snapshot_averaging=0.01, pool_trainer="batched")
    with pytest.raises(ValueError, match="snapshot_averaging"):
        HiP3("Hopper-v4", snapshot_averaging=-0.1)


def test_interrupted_offline_run_resumes_without_redoing_snapshots(tmp_path, hopper_dataset, monkeypatch):
    run_dir = str(tmp_path / "run")
    learn = MOSAIC.learn
    calls = {"n": 0}

    def learn_then_crash(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt("simulated interruption")
        return learn(self, *args, **kwargs)

    monkeypatch.setattr(MOSAIC, "learn", learn_then_crash)
    with pytest.raises(KeyboardInterrupt):
        HiP3("Hopper-v4", run_dir=run_dir, **TINY_HIP3).learn_offline(hopper_dataset)
    # Job 0 was interrupted in its 4th block: 2 global blocks and its v+ block (with its snapshot) are done.
    progress = read_progress(os.path.join(run_dir, "offline", "ref0"))
    assert progress["blocks_done"] == 3
    snapshot = os.path.join(run_dir, "offline", "ref0", "snapshots", "ref0-plus-0.zip")
    stamp = os.stat(snapshot).st_mtime_ns

    monkeypatch.setattr(MOSAIC, "learn", learn)
    calls_after = {"n": 0}

    def counting_learn(self, *args, **kwargs):
        calls_after["n"] += 1
        return learn(self, *args, **kwargs)

    monkeypatch.setattr(MOSAIC, "learn", counting_learn)
    hip3 = HiP3("Hopper-v4", run_dir=run_dir, **TINY_HIP3).learn_offline(hopper_dataset)
    # Job 0's buffer refill and its 1 block left, all 4 blocks of job 1: the finished snapshot was not redone.
    assert calls_after["n"] == 6
    assert os.stat(snapshot).st_mtime_ns == stamp
    assert len(hip3.pool) == 4
    # The first run's logs were kept: its 3 blocks in progress.csv, the resumed block in progress-1.csv.
    logs = os.path.join(run_dir, "offline", "ref0", "logs")
    before, after = (pd.read_csv(os.path.join(logs, name)) for name in ("progress.csv", "progress-1.csv"))
    assert len(before) == 3 and len(after) == 1
    assert after["train/n_updates"].iloc[0] > before["train/n_updates"].iloc[-1]
    assert sorted(os.listdir(os.path.join(run_dir, "offline", "ref1", "logs"))) == ["progress.csv"]
    whole = offline_module.read_job_log(logs)
    assert whole["train/n_updates"].tolist() == [*before["train/n_updates"], *after["train/n_updates"]]
    # The refill is outside the block's budget: the resumed block trained as many updates as an uninterrupted one.
    uninterrupted = HiP3("Hopper-v4", run_dir=str(tmp_path / "whole"), **TINY_HIP3).learn_offline(hopper_dataset)
    assert {e.name: e.step for e in hip3.pool} == {e.name: e.step for e in uninterrupted.pool}


def test_batched_pool_trainer_builds_the_pool_in_lockstep(offline_hip3, tmp_path, hopper_dataset):
    hip3 = HiP3("Hopper-v4", run_dir=str(tmp_path / "run"), pool_trainer="batched", **TINY_HIP3)
    hip3.learn_offline(hopper_dataset)
    # The same snapshots of the same vectors and steps as each vector trained alone, each a MOSAIC zip.
    entries = {entry.name: entry for entry in hip3.pool}
    assert entries.keys() == {entry.name for entry in offline_hip3.pool}
    for entry in offline_hip3.pool:
        np.testing.assert_allclose(entries[entry.name].reference_vector, entry.reference_vector)
        assert entries[entry.name].step == entry.step
    assert np.isfinite(hip3.pool.objectives).all()
    path = os.path.join(hip3.run_dir, "offline", "ref1", "snapshots", "ref1-minus-0.zip")
    assert isinstance(MOSAIC.load(path), MOSAIC)
    # Trained together, the vectors still trained apart: the two policies differ.
    observations = hopper_dataset.observations[:32]
    actions = [
        entries[f"ref{i}-minus-0"].load_model(device="cpu").predict(observations, deterministic=True)[0] for i in (0, 1)
    ]
    assert not np.allclose(actions[0], actions[1])


def test_lockstep_groups_train_in_processes_of_their_own(tmp_path, hopper_dataset):
    """n_jobs groups (vector i in group i mod n_jobs), one process each; a vector alone in its group trains as alone."""
    settings = {**TINY_HIP3, "n_reference_vectors": 3, "n_offline_policies": 9}
    grouped = HiP3("Hopper-v4", run_dir=str(tmp_path / "groups"), pool_trainer="batched", **{**settings, "n_jobs": 2})
    alone = HiP3("Hopper-v4", run_dir=str(tmp_path / "alone"), **settings)
    pools = [hip3.learn_offline(hopper_dataset).pool for hip3 in (grouped, alone)]
    entries = [{entry.name: entry for entry in pool} for pool in pools]
    assert entries[0].keys() == entries[1].keys() and len(entries[0]) == 6
    for name, entry in entries[1].items():
        assert entries[0][name].step == entry.step
        if name.startswith("ref1-"):
            np.testing.assert_allclose(entries[0][name].objectives, entry.objectives, rtol=1e-3)
    # Vectors 0 and 2 trained in one lockstep, whose random draws are not those of either alone.
    together = [name for name in entries[1] if not name.startswith("ref1-")]
    assert not np.allclose([entries[0][n].objectives for n in together], [entries[1][n].objectives for n in together])


def test_an_interrupted_lockstep_run_levels_its_jobs_and_resumes(offline_hip3, tmp_path, hopper_dataset, monkeypatch):
    run_dir = str(tmp_path / "run")
    finish = offline_module._OpenJob.finish_block
    calls = {"n": 0}

    def finish_then_crash(self, block):
        calls["n"] += 1
        if calls["n"] == 6:  # block 2 (v+) of job 1, after job 0 committed its own
            raise KeyboardInterrupt("simulated interruption")
        return finish(self, block)

    monkeypatch.setattr(offline_module._OpenJob, "finish_block", finish_then_crash)
    with pytest.raises(KeyboardInterrupt):
        HiP3("Hopper-v4", run_dir=run_dir, pool_trainer="batched", **TINY_HIP3).learn_offline(hopper_dataset)
    done = [read_progress(os.path.join(run_dir, "offline", f"ref{i}"))["blocks_done"] for i in (0, 1)]
    assert done == [3, 2]
    snapshot = os.path.join(run_dir, "offline", "ref0", "snapshots", "ref0-plus-0.zip")
    stamp = os.stat(snapshot).st_mtime_ns

    monkeypatch.setattr(offline_module._OpenJob, "finish_block", finish)
    lockstep_blocks = {"n": 0}
    lockstep_learn = LockstepMOSAIC.learn

    def counting_learn(self, *args, **kwargs):
        lockstep_blocks["n"] += 1
        return lockstep_learn(self, *args, **kwargs)

    monkeypatch.setattr(LockstepMOSAIC, "learn", counting_learn)
    hip3 = HiP3("Hopper-v4", run_dir=run_dir, pool_trainer="batched", **TINY_HIP3).learn_offline(hopper_dataset)
    # Job 1 caught up its v+ block alone, then both trained their v- block together; nothing finished was redone.
    assert lockstep_blocks["n"] == 1
    assert os.stat(snapshot).st_mtime_ns == stamp
    # Each resumed job refilled its buffer outside its budget: every snapshot at the uninterrupted run's update count.
    assert {e.name: e.step for e in hip3.pool} == {e.name: e.step for e in offline_hip3.pool}


def test_offline_temperature_rate_is_checked(tmp_path):
    with pytest.raises(ValueError, match="offline_ent_coef_learning_rate must be positive"):
        HiP3("Hopper-v4", run_dir=str(tmp_path), offline_ent_coef_learning_rate=0.0)


def test_pool_trainer_is_checked(tmp_path):
    with pytest.raises(ValueError, match="pool_trainer must be one of"):
        HiP3("Hopper-v4", run_dir=str(tmp_path), pool_trainer="threads")


def test_reusing_a_run_dir_with_other_settings_is_refused(tmp_path, hopper_dataset):
    run_dir = str(tmp_path / "run")
    HiP3("Hopper-v4", run_dir=run_dir, **TINY_HIP3).learn_offline(hopper_dataset)
    before = sorted(os.listdir(os.path.join(run_dir, "offline", "ref0", "snapshots")))
    with pytest.raises(ValueError, match="other settings"):
        HiP3("Hopper-v4", run_dir=run_dir, **{**TINY_HIP3, "block_steps": 30}).learn_offline(hopper_dataset)
    assert sorted(os.listdir(os.path.join(run_dir, "offline", "ref0", "snapshots"))) == before


def test_finetune_budget_counts_the_top_k_rollouts(offline_hip3, tmp_path):
    CountingWrapper.steps = 0
    env = CountingWrapper(gym.make("HopperNovel-v4"))
    offline_hip3.finetune(env, total_timesteps=250)
    assert offline_hip3.topk_steps > 0
    # Every real step of the online env is in the budget: the top-K rollouts plus the fine-tuning steps.
    assert CountingWrapper.steps == 250
    steps = [record["online_steps"] for record in offline_hip3.evaluations]
    assert steps[0] == offline_hip3.topk_steps and steps[-1] == 250
    # In between, the evaluation grid is the budget's (multiples of eval_freq), whatever the top-K rollouts used, plus
    # the points counted from the switch (learner steps 100, 250, ...).
    on_switch = {record["online_steps"] for record in offline_hip3.evaluations if record["learner_steps"] in SWITCH_STEPS}
    assert all(step % 100 == 0 or step in on_switch for step in steps[1:-1]) and len(steps) >= 3
    assert any(step % 100 == 0 and step not in on_switch for step in steps[1:-1])
    probabilities = offline_hip3.bandit_probabilities
    assert probabilities.shape == (250 - offline_hip3.topk_steps, 2)
    np.testing.assert_allclose(probabilities.sum(axis=1), 1.0, rtol=1e-6)
    # The pool's snapshots and the offline model are untouched by fine-tuning: the online stage works on copies.
    assert len(offline_hip3.arm_models) == 2
    saved = ProbabilisticEnsemble.load(os.path.join(offline_hip3.run_dir, "model", "ensemble.pt"))
    for before, after in zip(saved.network.parameters(), offline_hip3.ensemble.network.parameters()):
        assert torch.equal(before, after)


def test_save_load_acts_identically(offline_hip3, tmp_path, hopper_dataset):
    if not offline_hip3.arm_models:
        offline_hip3.finetune("Hopper-v4", total_timesteps=150)
    path = tmp_path / "hip3.zip"
    offline_hip3.save(path)
    loaded = HiP3.load(path, device="cpu")
    observations = hopper_dataset.observations[:32]
    np.testing.assert_array_equal(loaded.predict(observations)[0], offline_hip3.predict(observations)[0])
    single, _ = loaded.predict(observations[0])
    assert single.shape == (3,)
    assert loaded.pool.names == offline_hip3.pool.names
    assert len(loaded.evaluations) == len(offline_hip3.evaluations)
    with zipfile.ZipFile(path) as archive:
        assert {"hip3.json", "ensemble.pt", "pool.zip", "online/policy-0.zip", "online/bandit.pkl"} <= set(archive.namelist())
    (tmp_path / "bad.zip").write_bytes(b"nope")
    with pytest.raises(ValueError, match="not a readable HiP3 zip"):
        HiP3.load(tmp_path / "bad.zip")


def test_bad_inputs(tmp_path, offline_hip3):
    with pytest.raises(ValueError, match="Unknown env id"):
        HiP3("NoSuchEnv-v0", **TINY_HIP3)
    cheetah = as_offline_dataset(
        {
            "observations": np.zeros((10, 17), np.float32),
            "actions": np.zeros((10, 6), np.float32),
            "rewards": np.zeros(10, np.float32),
            "next_observations": np.zeros((10, 17), np.float32),
            "terminals": np.zeros(10, bool),
        },
        env_id="HalfCheetah-v4",
    )
    with pytest.raises(ValueError, match="does not fit Hopper-v4"):
        HiP3("Hopper-v4", run_dir=str(tmp_path / "x"), **TINY_HIP3).learn_offline(cheetah)
    with pytest.raises(ValueError, match="exceeds"):
        HiP3("Hopper-v4", **{**TINY_HIP3, "n_online_policies": 5})
    # Refused at construction, before any offline work is spent.
    with pytest.raises(ValueError, match="takes no argument omega"):
        HiP3("Hopper-v4", **{**TINY_HIP3, "bandit": "exp_weight", "bandit_kwargs": {"omega": 1.0}})
    too_many = HiP3("Hopper-v4", **{**TINY_HIP3, "n_online_policies": 4, "n_offline_policies": 4})
    too_many.pool = offline_hip3.pool.top_k(3)
    too_many.ensemble = offline_hip3.ensemble
    with pytest.raises(ValueError, match="exceeds the pool"):
        too_many.finetune("Hopper-v4", total_timesteps=100)
    with pytest.raises(ValueError, match="Unknown env id"):
        offline_hip3.finetune("NoSuchEnv-v0", total_timesteps=100)
    with pytest.raises(ValueError, match="do not match"):
        offline_hip3.finetune("HalfCheetah-v4", total_timesteps=100)


def test_pool_metrics_are_logged_under_morl_baselines_keys(offline_hip3):
    metrics = offline_hip3.pool.metrics(reference_point=offline_hip3.pool.objectives.min(axis=0) - 1.0)
    points = offline_hip3.pool.objectives
    dominated = [any((other >= point).all() and (other > point).any() for other in points) for point in points]
    assert metrics["cardinality"] == len(points) - sum(dominated) >= 1
    assert metrics["hypervolume"] > 0
    logged = pd.read_csv(os.path.join(offline_hip3.run_dir, "offline", "progress.csv"))
    assert {"eval/hypervolume", "eval/eum", "eval/cardinality"} <= set(logged.columns)
    assert logged["eval/cardinality"].iloc[-1] == metrics["cardinality"]


class ConstantPolicy:
    def __init__(self, action: float) -> None:
        self.action = action

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.full((len(observation), 1), self.action, dtype=np.float32), None


def test_fitted_q_evaluation_recovers_known_values():
    # One-step episodes with reward a: a constant policy's value is its action.
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(2000, 1)).astype(np.float32)
    observations = np.zeros((2000, 1), dtype=np.float32)
    data = as_offline_dataset(
        {
            "observations": observations,
            "actions": actions,
            "rewards": actions[:, 0],
            "next_observations": observations,
            "terminals": np.ones(2000, dtype=bool),
        }
    )
    estimates = [fitted_q_evaluation(ConstantPolicy(a), data, n_steps=600, hidden_sizes=(32, 32), seed=0) for a in (0.6, -0.4)]
    np.testing.assert_allclose(estimates, [0.6, -0.4], atol=0.1)


def test_fqe_top_k_spends_no_real_steps(offline_hip3, hopper_dataset):
    hip3 = HiP3(
        "Hopper-v4", run_dir=offline_hip3.run_dir, **{**TINY_HIP3, "topk_method": "fqe", "fqe_kwargs": {"n_steps": 30}}
    )
    hip3.learn_offline(hopper_dataset)
    assert all("fqe" in entry.info for entry in hip3.pool)
    CountingWrapper.steps = 0
    chosen, steps, transitions, rollouts = hip3._select_online_policies(
        hip3._online_vec_env(CountingWrapper(gym.make("Hopper-v4")))
    )
    assert steps == 0 and CountingWrapper.steps == 0 and transitions == [] and rollouts == [[]] * len(chosen)
    best = max(hip3.pool, key=lambda entry: entry.info["fqe"])
    observations = hopper_dataset.observations[:5]
    np.testing.assert_array_equal(
        chosen[0].predict(observations, deterministic=True)[0],
        best.load_model("cpu").predict(observations, deterministic=True)[0],
    )
    hip3.finetune(CountingWrapper(gym.make("Hopper-v4")), total_timesteps=120)
    assert hip3.topk_steps == 0 and CountingWrapper.steps == 120


def test_online_top_k_is_ordered_best_first_by_its_rollouts(offline_hip3, monkeypatch):
    # The bandit breaks its first ties toward the first arm: the top-K must come best first.
    scores = iter([1.0, 3.0, 2.0, 0.0])
    monkeypatch.setattr(offline_hip3, "_short_rollouts", lambda model, venv, n_episodes, horizon: (next(scores), []))
    monkeypatch.setattr(offline_hip3, "n_online_policies", 3)
    chosen, _, _, _ = offline_hip3._select_online_policies(offline_hip3._online_vec_env(gym.make("Hopper-v4")))
    observations = as_offline_dataset(hopper_random_transitions(20, seed=1)).observations
    expected = [offline_hip3.pool[i].load_model("cpu") for i in (1, 2, 0)]
    for model, reference in zip(chosen, expected, strict=True):
        np.testing.assert_array_equal(
            model.predict(observations, deterministic=True)[0], reference.predict(observations, deterministic=True)[0]
        )


def test_top_k_finalists_are_ranked_on_their_whole_episodes(offline_hip3, monkeypatch):
    # Stage 1 ranks the pool 1, 2, 0, 3; the 3 finalists' whole episodes rank them 0, 2, 1: the top 2 are 0 and 2.
    first, second, calls = iter([1.0, 3.0, 2.0, 0.0]), {1: 5.0, 2: 7.0, 0: 9.0}, []
    pool_index = {entry.model_bytes: i for i, entry in enumerate(offline_hip3.pool)}
    load = offline_hip3.pool_algorithm.load

    def rollouts(model, venv, n_episodes, horizon):
        calls.append((model.index, n_episodes, horizon))
        return (next(first) if len(calls) <= 4 else second[model.index]), []

    def load_and_name(buffer, device):
        model = load(buffer, device=device)
        model.index = pool_index[buffer.getvalue()]
        return model

    monkeypatch.setattr(offline_hip3, "_short_rollouts", rollouts)
    monkeypatch.setattr(offline_hip3.pool_algorithm, "load", load_and_name)
    monkeypatch.setattr(offline_hip3, "topk_finalists", 3)
    monkeypatch.setattr(offline_hip3, "topk_finalist_episodes", 4)
    chosen, _, _, _ = offline_hip3._select_online_policies(offline_hip3._online_vec_env(gym.make("Hopper-v4")))
    assert [model.index for model in chosen] == [0, 2]
    # Stage 2 plays only the finalists, each 4 whole episodes (to Hopper's time limit of 1000 steps).
    assert calls[:4] == [(i, TINY_HIP3["topk_rollouts"], TINY_HIP3["topk_horizon"]) for i in range(4)]
    assert calls[4:] == [(i, 4, 1000) for i in (1, 2, 0)]
    # Fewer finalists than K are raised to K: the second stage ranks every policy it selects (here 2, 1 reranked).
    first, calls = iter([1.0, 3.0, 2.0, 0.0]), []
    monkeypatch.setattr(offline_hip3, "topk_finalists", 1)
    chosen, _, _, _ = offline_hip3._select_online_policies(offline_hip3._online_vec_env(gym.make("Hopper-v4")))
    assert calls[4:] == [(i, 4, 1000) for i in (1, 2)] and [model.index for model in chosen] == [2, 1]
    for bad in ({"topk_finalists": -1}, {"topk_finalists": 3, "topk_method": "pareto"}, {"topk_finalist_episodes": 0}):
        with pytest.raises(ValueError, match="topk_finalist"):
            HiP3("Hopper-v4", **{**TINY_HIP3, **bad})


def test_top_k_finalists_play_whole_episodes_in_the_budget_and_deployment_compares_whole_episodes(
    offline_hip3, monkeypatch, tmp_path
):
    settings = {"keep_pool_policies": True, "warm_start_bandit": True, "topk_finalists": 3, "topk_finalist_episodes": 2}
    for key, value in settings.items():
        monkeypatch.setattr(offline_hip3, key, value)
    kept, select = [], offline_hip3._select_online_policies

    def select_and_keep(venv):
        chosen = select(venv)
        kept.append(chosen)
        return chosen

    kept_learner, make_learner = [], offline_hip3._make_learner

    def make_and_keep(*args):
        kept_learner.append(make_learner(*args))
        return kept_learner[-1]

    monkeypatch.setattr(offline_hip3, "_select_online_policies", select_and_keep)
    monkeypatch.setattr(offline_hip3, "_make_learner", make_and_keep)
    CountingWrapper.steps = 0
    offline_hip3.finetune(CountingWrapper(gym.make("Hopper-v4")), total_timesteps=400, log_dir=str(tmp_path))
    _, steps, transitions, rollouts = kept[0]
    # Every real step the selection took is in the budget and in D_E's first transitions.
    assert offline_hip3.topk_steps == steps == len(transitions) and CountingWrapper.steps == 400
    horizon = TINY_HIP3["topk_horizon"]
    for k, episodes in enumerate(rollouts):
        first, whole = episodes[: TINY_HIP3["topk_rollouts"]], episodes[TINY_HIP3["topk_rollouts"] :]
        assert len(whole) == 2 and all(len(episode) <= horizon for episode in first)
        # A finalist's episodes run to their end (termination or the time limit), past the first stage's cut.
        assert all(bool(episode[-1][4][0]) for episode in whole)
        # The kept side holds the finalist episodes' whole returns, the measure that ranked the top K, and the copies'
        # episodes are measured whole too: a cut return would favour a policy that earns fast and falls.
        returns = [sum(float(t[3][0]) for t in episode) for episode in whole]
        assert offline_hip3.bandit.counts[k, 0] == len(returns)
        np.testing.assert_allclose(offline_hip3.bandit.recent[k, 0, : len(returns)], returns)
    assert offline_hip3.deployment_horizon(1000) == 1000 and kept_learner[0].episode_start.choice.horizon == 1000


class TrainingStartProbe(BaseCallback):
    """Records what the online learner holds when its training starts (after the other callbacks' starts)."""

    def _on_training_start(self) -> None:
        learner = self.model
        self.real_transitions = learner.replay_buffer.size()
        self.model_transitions = learner.replay_buffer.model_buffer.size()
        self.optimizer_states = [len(arm.policy.actor.optimizer.state) for arm in learner.arms]
        self.temperatures = [float(torch.exp(arm.log_ent_coef).item()) for arm in learner.arms]
        self.first_actions = learner.replay_buffer.actions[: self.real_transitions, 0].copy()

    def _on_step(self) -> bool:
        return True


def test_online_stage_starts_from_the_top_k_steps_and_the_offline_model(offline_hip3, monkeypatch):
    # TINY_HIP3's top-K uses about 80 real steps; lower the first-rollout threshold below that.
    monkeypatch.setattr(hip3_module, "INITIAL_ROLLOUT_STATES", 10)
    probe = TrainingStartProbe()
    offline_hip3.max_ent_coef = 1e-3
    try:
        offline_hip3.finetune("Hopper-v4", total_timesteps=150, callback=probe)
    finally:
        offline_hip3.max_ent_coef = TINY_HIP3.get("max_ent_coef", 1.0)
    # The selection's real steps are D_E's first transitions (their actions in SB3's [-1, 1] buffer units) ...
    assert probe.real_transitions == offline_hip3.topk_steps > 0
    assert np.all(np.abs(probe.first_actions) <= 1.0)
    # ... and the offline model fills D_M from them before the first update: one batch of rollouts.
    assert probe.model_transitions == TINY_HIP3["online_rollout_batch_size"]
    # Each arm starts with fresh Adam moments and a temperature under the cap.
    assert probe.optimizer_states == [0, 0]
    assert all(temperature <= 1e-3 * (1 + 1e-5) for temperature in probe.temperatures)


def test_deterministic_actions_break_ties_toward_the_best_ranked_policy(offline_hip3):
    if not offline_hip3.arm_models:
        offline_hip3.finetune("Hopper-v4", total_timesteps=150)
    fresh = make_bandit("linucb", len(offline_hip3.arm_models), offline_hip3.observation_space.shape[0])
    trained = offline_hip3.bandit
    offline_hip3.bandit = fresh  # every arm ties before any update
    try:
        observations = np.random.default_rng(0).normal(size=(6, offline_hip3.observation_space.shape[0]))
        expected = offline_hip3.arm_models[0].predict(observations.astype(np.float32), deterministic=True)[0]
        np.testing.assert_array_equal(offline_hip3.predict(observations, deterministic=True)[0], expected)
    finally:
        offline_hip3.bandit = trained


def test_finished_offline_jobs_are_not_reopened(offline_hip3, hopper_dataset):
    logs = os.path.join(offline_hip3.run_dir, "offline", "ref0", "logs", "progress.csv")
    stamp, size = os.stat(logs).st_mtime_ns, os.path.getsize(logs)
    again = HiP3("Hopper-v4", run_dir=offline_hip3.run_dir, **TINY_HIP3).learn_offline(hopper_dataset)
    # The online jobs of a benchmark call learn_offline on the shared pool: its training logs must survive that.
    assert (os.stat(logs).st_mtime_ns, os.path.getsize(logs)) == (stamp, size) and size > 0
    assert [entry.name for entry in again.pool] == [entry.name for entry in offline_hip3.pool]


def test_every_reference_vector_reads_one_objective_scale_from_the_data(offline_hip3, hopper_dataset, tmp_path):
    scale, kappa = offline_hip3.objective_scale, offline_hip3.kappa_value
    # kappa="auto": the median u_hat of the dataset's transitions under the fitted model is 0.5.
    u = offline_hip3.ensemble.predict(hopper_dataset.observations, hopper_dataset.actions, deterministic=True)[2]
    assert np.median(np.exp(-u / kappa)) == pytest.approx(0.5, abs=0.02)
    assert scale.reward_bounds[0] < np.median(hopper_dataset.rewards) < scale.reward_bounds[1]
    assert scale.horizon == pytest.approx(1 / (1 - 0.99 * (1 - hopper_dataset.terminals.mean())), rel=0.05)
    for entry in offline_hip3.pool:
        model = entry.load_model("cpu")
        assert model.kappa == kappa and model.current_objective_scale() == scale, entry.name
    path = tmp_path / "hip3.zip"
    offline_hip3.save(path)
    loaded = HiP3.load(path, device="cpu", run_dir=str(tmp_path / "run"))
    assert loaded.objective_scale == scale and loaded.kappa_value == kappa
    np.testing.assert_allclose(loaded.normalized_pool_objectives(), offline_hip3.normalized_pool_objectives())


def test_kappa_must_be_auto_or_positive():
    with pytest.raises(ValueError, match="kappa"):
        HiP3("Hopper-v4", kappa=-1.0, **{k: v for k, v in TINY_HIP3.items() if k != "seed"})


def test_online_loop_trains_only_the_arm_that_acted_and_evaluates_at_the_switch(offline_hip3):
    offline_hip3.finetune("Hopper-v4", total_timesteps=400)
    learner_steps = 400 - offline_hip3.topk_steps
    # One bandit decision per real step after the top-K selection (lines 22-23).
    assert offline_hip3.bandit_probabilities.shape == (learner_steps, TINY_HIP3["n_online_policies"])
    # Line 27: the acting arm alone gets gradient_steps updates per real step, and every update is counted.
    assert offline_hip3.arm_updates.sum() == TINY_HIP3["gradient_steps"] * learner_steps
    # Evaluated before the first update (learner step 0) and 100 and 250 steps after the switch, off the eval grid.
    steps = {record["learner_steps"] for record in offline_hip3.evaluations}
    assert {0, 100, 250} <= steps
    first = offline_hip3.evaluations[0]
    assert first["learner_steps"] == 0 and first["online_steps"] == offline_hip3.topk_steps


def test_predict_names_the_shape_it_expects(offline_hip3):
    if not offline_hip3.arm_models:
        offline_hip3.finetune("Hopper-v4", total_timesteps=150)
    with pytest.raises(ValueError, match=r"expects observations of shape \(11,\) or \(n, 11\) for Hopper-v4, got \(5,\)"):
        offline_hip3.predict(np.zeros(5))
    assert offline_hip3.predict(np.zeros((3, 11)))[0].shape == (3, 3)


def test_a_run_dir_reused_with_another_dataset_is_refused(offline_hip3, hopper_dataset):
    other = as_offline_dataset(hopper_random_transitions(2000, seed=1))
    assert other.content_hash() != hopper_dataset.content_hash()
    settings = {key: value for key, value in TINY_HIP3.items()}
    with pytest.raises(ValueError, match="holds a model fitted with another dataset_sha256"):
        HiP3("Hopper-v4", run_dir=offline_hip3.run_dir, **settings).learn_offline(other)
    # The same dataset resumes: the pool comes back as it was.
    again = HiP3("Hopper-v4", run_dir=offline_hip3.run_dir, **settings).learn_offline(hopper_dataset)
    np.testing.assert_array_equal(again.pool.objectives, offline_hip3.pool.objectives)


def test_the_same_seed_reproduces_a_run_bit_for_bit(tmp_path, hopper_dataset):
    runs = []
    for name in ("first", "second"):
        hip3 = HiP3("Hopper-v4", run_dir=str(tmp_path / name), **TINY_HIP3).learn_offline(hopper_dataset)
        hip3.finetune("Hopper-v4", total_timesteps=200)
        runs.append(hip3)
    np.testing.assert_array_equal(runs[0].pool.objectives, runs[1].pool.objectives)
    assert runs[0].evaluations == runs[1].evaluations
    np.testing.assert_array_equal(runs[0].bandit_probabilities, runs[1].bandit_probabilities)


class CriticProbe(BaseCallback):
    """At the switch and after the last step: what SAC trains for the active arm, on a fixed batch."""

    def _on_training_start(self) -> None:
        learner = self.model
        self.batch = learner.replay_buffer._sample_mixed(64, None)
        self.start = self._read(learner, learner.active_arm)

    def _read(self, learner, index):
        arm = learner.arms[index]
        obs, actions = self.batch.observations, self.batch.actions
        with torch.no_grad():
            return {
                "arm": index,
                "critic": [q.clone() for q in learner.critic(obs, actions)],
                "q_r": [q.clone() for q in arm.policy.critic(obs, actions)],
                "q_u": [q.clone() for q in arm.policy.critic_u(obs, actions)],
                "bonus": None
                if learner.replay_buffer.reward_bonus is None
                else learner.replay_buffer.reward_bonus(obs, actions),
                "critic_is_policys": learner.critic is arm.policy.critic,
                "updates": int(learner.arm_updates[index]),
            }

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        self.end = self._read(self.model, self.start["arm"])


def test_tradeoff_arms_train_q_r_plus_weighted_q_u_on_the_reward_plus_weighted_u_hat(offline_hip3):
    probe = CriticProbe()
    offline_hip3.online_objective = "tradeoff"
    try:
        offline_hip3.finetune("Hopper-v4", total_timesteps=150, callback=probe)
    finally:
        offline_hip3.online_objective = "reward"
    start, arm = probe.start, probe.start["arm"]
    model = offline_hip3.arm_models[arm]
    scale, (v_r, v_u) = model.current_objective_scale(), model.reference_vector
    spans = (scale.reward_bounds[1] - scale.reward_bounds[0], scale.utility_bounds[1] - scale.utility_bounds[0])
    weight = (v_u / spans[1]) / (v_r / spans[0])
    assert model.utility_weight() == pytest.approx(weight) and weight > 0
    # SAC's critic is Q_r + w Q_u of the arm's two offline critics ...
    for q, q_r, q_u in zip(start["critic"], start["q_r"], start["q_u"]):
        torch.testing.assert_close(q, q_r + weight * q_u)
    # ... trained on the reward plus w u_hat of the online model, u_hat = exp(-u / kappa) at the env-unit action.
    obs, actions = probe.batch.observations, probe.batch.actions
    env_actions = model.policy.unscale_action(actions.numpy())
    u = offline_hip3.ensemble.predict(obs.numpy(), env_actions, deterministic=True)[2]
    expected = weight * np.exp(-u / offline_hip3.kappa_value)
    np.testing.assert_allclose(start["bonus"].numpy()[:, 0], expected, rtol=1e-4)
    # Both of the arm's critics learn online.
    assert probe.end["updates"] > 0
    assert not torch.allclose(probe.end["q_u"][0], start["q_u"][0])
    assert not torch.allclose(probe.end["q_r"][0], start["q_r"][0])


def test_tradeoff_start_arms_start_from_q_r_plus_weighted_q_u_and_learn_the_reward_alone(offline_hip3, monkeypatch):
    probe = CriticProbe()
    monkeypatch.setattr(offline_hip3, "online_objective", "tradeoff_start")
    # No u_hat is read online: the utility of the online model is never built.
    monkeypatch.setattr(offline_hip3, "_utility_fn", lambda ensemble: pytest.fail("tradeoff_start reads no u_hat"))
    offline_hip3.finetune("Hopper-v4", total_timesteps=150, callback=probe)
    start, model = probe.start, offline_hip3.arm_models[probe.start["arm"]]
    weight = model.utility_weight()
    for q, q_r, q_u in zip(start["critic"], start["q_r"], start["q_u"]):
        torch.testing.assert_close(q, q_r + weight * q_u)
    # The sampled rewards are the reward's own, and both critics learn from them.
    assert start["bonus"] is None and not start["critic_is_policys"]
    assert probe.end["updates"] > 0
    assert not torch.allclose(probe.end["q_u"][0], start["q_u"][0])


def test_reward_objective_is_plain_sac_on_the_reward(offline_hip3):
    probe = CriticProbe()
    offline_hip3.finetune("Hopper-v4", total_timesteps=150, callback=probe)
    assert probe.start["critic_is_policys"] and probe.start["bonus"] is None


class BrakeProbe(BaseCallback):
    """At the switch: the active arm's critic as SAC's critic loss and actor loss read it, on a fixed batch."""

    def _on_training_start(self) -> None:
        learner = self.model
        self.batch = learner.replay_buffer._sample_mixed(64, None)
        obs, actions = self.batch.observations, self.batch.actions
        arm = learner.arms[learner.active_arm]
        with torch.no_grad():
            self.plain = [q.clone() for q in arm.policy.critic(obs, actions)]
            self.regression = [q.clone() for q in learner.critic(obs, actions)]
        self.actor_view = [q.detach().clone() for q in learner.critic(obs, actions.clone().requires_grad_(True))]
        self.target_is_policys = learner.critic_target is arm.policy.critic_target
        self.same_parameters = all(a is b for a, b in zip(learner.critic.parameters(), arm.policy.critic.parameters()))

    def _on_step(self) -> bool:
        return True


def test_the_uncertainty_brake_adds_c_u_hat_to_the_actors_critic_only(offline_hip3):
    probe, coef = BrakeProbe(), 7.0
    offline_hip3.uncertainty_brake = coef
    try:
        offline_hip3.finetune("Hopper-v4", total_timesteps=150, callback=probe)
    finally:
        offline_hip3.uncertainty_brake = 0.0
    # The critic's regression and target see the plain critic (the same parameters, so Polyak pairs them) ...
    for q, plain in zip(probe.regression, probe.plain):
        torch.testing.assert_close(q, plain)
    assert probe.target_is_policys and probe.same_parameters
    # ... the actor's reparametrized actions see Q + c u_hat of the online model (at the switch: the offline one).
    obs, actions = probe.batch.observations, probe.batch.actions
    model = offline_hip3.arm_models[0]
    u = offline_hip3.ensemble.predict(obs.numpy(), model.policy.unscale_action(actions.numpy()), deterministic=True)[2]
    expected = coef * np.exp(-u / offline_hip3.kappa_value)
    for q, plain in zip(probe.actor_view, probe.plain):
        np.testing.assert_allclose((q - plain).numpy()[:, 0], expected, rtol=1e-4, atol=1e-5)


def test_the_uncertainty_brake_pushes_the_action_toward_higher_u_hat():
    critic = torch.nn.Module()
    critic.forward = lambda obs, actions: (actions.sum(dim=1, keepdim=True),) * 2  # the critic pulls every action up
    brake = UncertaintyBrake(critic, lambda obs, actions: torch.exp(-(actions**2).sum(dim=1, keepdim=True)), coef=10.0)
    actions = torch.full((4, 2), 0.5, requires_grad=True)
    torch.min(torch.cat(brake(torch.zeros(4, 3), actions), dim=1), dim=1)[0].sum().backward()
    # d/da (a + 10 exp(-|a|^2)) at a = (0.5, 0.5): 1 - 20 * 0.5 * exp(-0.5) < 0: the brake outweighs the pull.
    np.testing.assert_allclose(actions.grad.numpy(), 1 - 10.0 * np.exp(-0.5), rtol=1e-5)
    with pytest.raises(ValueError, match="uncertainty_brake"):
        HiP3("Hopper-v4", uncertainty_brake=-1.0)


def test_online_objective_must_be_known():
    with pytest.raises(ValueError, match="online_objective"):
        HiP3("Hopper-v4", online_objective="pessimism")


class ActorProbe(BaseCallback):
    """Every arm's actor weights at the switch and at the end, and the updates each arm received."""

    def _on_training_start(self) -> None:
        self.start = [[p.detach().clone() for p in arm.policy.actor.parameters()] for arm in self.model.arms]

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        self.end = [[p.detach().clone() for p in arm.policy.actor.parameters()] for arm in self.model.arms]
        self.updates = self.model.arm_updates.copy()


@pytest.mark.parametrize("anchor_coef", [0.0, 1.0])
def test_the_anchor_pulls_each_trained_actor_back_to_its_pool_policy(offline_hip3, anchor_coef):
    probe = ActorProbe()
    offline_hip3.anchor_coef = anchor_coef
    try:
        offline_hip3.finetune("Hopper-v4", total_timesteps=150, callback=probe)
    finally:
        offline_hip3.anchor_coef = 0.0
    trained = [k for k, updates in enumerate(probe.updates) if updates > 0]
    assert trained
    for k in trained:
        same = all(torch.allclose(a, b) for a, b in zip(probe.start[k], probe.end[k]))
        # b = 0: SAC moves the actor; b = 1: every update is undone, the arm acts as its pool policy.
        assert same == (anchor_coef == 1.0)


def test_the_anchors_fall_linearly_to_zero_over_anchor_steps():
    schedule = SimpleNamespace(anchor_steps=100)
    decays = [HierarchicalSAC.anchor_decay(schedule, t) for t in (0, 50, 100, 200)]  # type: ignore[arg-type]
    assert decays == pytest.approx([1.0, 0.5, 0.0, 0.0])
    assert HierarchicalSAC.anchor_decay(SimpleNamespace(anchor_steps=None), 10**6) == 1.0  # type: ignore[arg-type]


class BehaviourAnchorProbe(BrakeProbe):
    """BrakeProbe, and the active arm's pool actions on its batch at the switch and the anchor's reference at the end."""

    def _on_training_start(self) -> None:
        super()._on_training_start()
        self.arm = self.model.active_arm
        with torch.no_grad():
            self.pool_actions = self.model.arms[self.arm].policy.actor(self.batch.observations, deterministic=True)

    def _on_training_end(self) -> None:
        arm = self.model.arms[self.arm]
        with torch.no_grad():
            self.reference_at_end = arm.behaviour_anchor.reference_fn(self.batch.observations)
            self.actions_at_end = arm.policy.actor(self.batch.observations, deterministic=True)
        self.updates = self.model.arm_updates[self.arm]


def test_the_behaviour_anchor_subtracts_the_pull_to_the_pool_actions_from_the_actors_critic_only(offline_hip3):
    probe, coef = BehaviourAnchorProbe(), 3.0
    offline_hip3.behaviour_anchor = coef
    try:
        offline_hip3.finetune("Hopper-v4", total_timesteps=150, callback=probe)
    finally:
        offline_hip3.behaviour_anchor = 0.0
    for q, plain in zip(probe.regression, probe.plain):
        torch.testing.assert_close(q, plain)
    assert probe.target_is_policys and probe.same_parameters
    # The actor's view: Q - beta mean|min Q| |a - mu_0(s)|^2, mu_0 the pool policy's deterministic action.
    actions = probe.batch.actions
    scale = torch.min(torch.cat(probe.plain, dim=1), dim=1)[0].abs().mean()
    expected = -coef * scale * ((actions - probe.pool_actions) ** 2).sum(dim=1, keepdim=True)
    for q, plain in zip(probe.actor_view, probe.plain):
        torch.testing.assert_close(q - plain, expected, rtol=1e-4, atol=1e-5)
    # mu_0 stays the policy at the switch while SAC moves the actor.
    assert probe.updates > 0
    torch.testing.assert_close(probe.reference_at_end, probe.pool_actions)
    assert not torch.allclose(probe.actions_at_end, probe.pool_actions)


def test_the_conservative_penalty_lowers_the_critic_off_the_batch_actions_and_raises_it_on_them():
    model = SAC("MlpPolicy", "Pendulum-v1", seed=0)
    critic, actor = model.policy.critic, model.policy.actor
    observations = torch.as_tensor(np.stack([model.observation_space.sample() for _ in range(32)]))
    batch = SimpleNamespace(observations=observations, actions=torch.zeros(32, 1))  # every stored action is 0
    penalty = ConservativePenalty(critic, actor, lambda n: batch, coef=1.0, n_states=32)
    corners = torch.ones(32, 1)

    def gap() -> float:
        with torch.no_grad():
            return float(torch.min(critic(observations, batch.actions)[0] - critic(observations, corners)[0]))

    before = penalty.penalty().item()
    handle = critic.optimizer.register_step_pre_hook(penalty)
    for _ in range(200):  # no TD loss: the optimizer steps on the penalty's gradient alone
        critic.optimizer.zero_grad()
        critic.optimizer.step()
    handle.remove()
    # Minimizing log-mean-exp over the box minus Q at the stored actions: the stored action ends above the corner.
    assert gap() > 0.5
    assert penalty.last_value < before
    penalty.coef = 0.0
    unchanged = [p.detach().clone() for p in critic.parameters()]
    critic.optimizer.register_step_pre_hook(penalty)
    critic.optimizer.zero_grad()
    critic.optimizer.step()
    assert all(torch.equal(a, b) for a, b in zip(unchanged, critic.parameters()))


class PenaltyProbe(BaseCallback):
    """The penalty's weight on the acting arm at every real step, and whether its optimizer is hooked while learning."""

    def __init__(self) -> None:
        super().__init__()
        self.coefs: dict[int, float] = {}

    def _on_step(self) -> bool:
        arm = self.model.arms[self.model.active_arm]
        self.coefs[self.model.num_timesteps] = arm.conservative.coef
        self.hooked = len(arm.policy.critic.optimizer._optimizer_step_pre_hooks)
        self.optimizer = arm.policy.critic.optimizer
        return True


def test_the_conservative_penalty_decays_over_anchor_steps_and_is_unhooked_after_learning(offline_hip3, tmp_path):
    probe = PenaltyProbe()
    offline_hip3.conservative_coef, offline_hip3.anchor_steps = 2.0, 40
    try:
        offline_hip3.finetune("Hopper-v4", total_timesteps=150, callback=probe, log_dir=str(tmp_path))
    finally:
        offline_hip3.conservative_coef, offline_hip3.anchor_steps = 0.0, None
    # Set before each real step t of the learner from anchor_decay(t): 2 (1 - t / 40), 0 once released.
    for t, coef in probe.coefs.items():
        assert coef == pytest.approx(2.0 * max(0.0, 1 - t / 40))
    assert max(probe.coefs) > 40
    assert probe.hooked == 1
    assert len(probe.optimizer._optimizer_step_pre_hooks) == 0
    progress = pd.read_csv(tmp_path / "progress.csv")
    assert progress["train/conservative_penalty"].notna().any()
    with pytest.raises(ValueError, match="conservative_coef"):
        HiP3("Hopper-v4", conservative_coef=-1.0)


def test_the_behaviour_anchor_pulls_the_action_back_toward_the_pool_policys():
    critic = torch.nn.Module()
    critic.forward = lambda obs, actions: (actions.sum(dim=1, keepdim=True),) * 2  # the critic pulls every action up
    anchor = BehaviourAnchor(critic, lambda obs: torch.zeros(len(obs), 2), coef=2.0)
    actions = torch.full((4, 2), 0.5, requires_grad=True)
    torch.min(torch.cat(anchor(torch.zeros(4, 3), actions), dim=1), dim=1)[0].sum().backward()
    # d/da (sum a - 2 mean|Q| |a|^2) at a = (0.5, 0.5), mean|Q| = 1 held fixed: 1 - 2 * 2 * 0.5 < 0: back toward 0.
    np.testing.assert_allclose(actions.grad.numpy(), -1.0, rtol=1e-6)
    # Off the actor's call (replay or target actions, no gradient) the critic is unchanged.
    replay = torch.full((4, 2), 0.5)
    torch.testing.assert_close(anchor(torch.zeros(4, 3), replay)[0], torch.ones(4, 1))
    with pytest.raises(ValueError, match="behaviour_anchor"):
        HiP3("Hopper-v4", behaviour_anchor=-1.0)


@pytest.mark.parametrize("kwargs", [{"anchor_coef": 1.5}, {"anchor_coef": -0.1}, {"anchor_steps": 0}])
def test_the_anchor_settings_are_checked(kwargs):
    with pytest.raises(ValueError, match="anchor"):
        HiP3("Hopper-v4", **kwargs)


def test_behaviour_cloning_starts_every_policy_at_the_datas_actions(tmp_path, hopper_dataset, monkeypatch):
    # Actions that a state determines, so that a policy can be cloned from them.
    observations = hopper_dataset.observations
    standardized = (observations - observations.mean(axis=0)) / observations.std(axis=0)
    actions = np.tanh(standardized[:, 2:5]).astype(np.float32)
    dataset = as_offline_dataset({**hopper_dataset.to_dict(), "actions": actions})
    # No MOSAIC gradient step: every snapshot is the policy as line 6 initialized it.
    monkeypatch.setattr(MOSAIC, "train", lambda self, gradient_steps, batch_size=64: None)
    errors = {}
    for bc_steps in (0, 1000):
        run_dir = str(tmp_path / f"bc{bc_steps}")
        hip3 = HiP3("Hopper-v4", run_dir=run_dir, **{**TINY_HIP3, "bc_steps": bc_steps}).learn_offline(dataset)
        errors[bc_steps] = []
        for entry in hip3.pool:
            model = MOSAIC.load(io.BytesIO(entry.model_bytes), device="cpu")
            predicted, _ = model.predict(dataset.observations, deterministic=True)
            errors[bc_steps].append(float(((predicted - actions) ** 2).mean()))
    assert max(errors[1000]) < 0.3 * min(errors[0])
    logged = pd.read_csv(os.path.join(str(tmp_path), "bc1000", "offline", "ref0", "logs", "progress.csv"))
    assert logged["bc/mse_last"].dropna().iloc[0] < logged["bc/mse_first"].dropna().iloc[0] / 2
    # A run without behaviour cloning describes its jobs as before the option existed (old run folders resume).
    with open(os.path.join(str(tmp_path), "bc0", "offline", "ref0", "job.json")) as file:
        assert "bc_steps" not in json.load(file)


def test_every_reference_vector_starts_from_the_shared_start_and_then_trains_apart(tmp_path, hopper_dataset, monkeypatch):
    # No MOSAIC gradient step: every snapshot holds the actor its vector started with.
    train = MOSAIC.train
    monkeypatch.setattr(MOSAIC, "train", lambda self, gradient_steps, batch_size=64: None)
    actors = {}
    for shared in (0, 2):
        hip3 = HiP3("Hopper-v4", run_dir=str(tmp_path / f"shared{shared}"), shared_start_blocks=shared, **TINY_HIP3)
        pool = hip3.learn_offline(hopper_dataset).pool
        actors[shared] = [
            torch.cat([p.flatten() for p in MOSAIC.load(io.BytesIO(e.model_bytes), device="cpu").actor.parameters()])
            for e in pool
        ]
    start_dir = tmp_path / "shared2" / "offline" / "start"
    start = MOSAIC.load(offline_module.finished_start(hip3._shared_start_job(hopper_dataset)), device="cpu")
    start_actor = torch.cat([p.flatten() for p in start.actor.parameters()])
    # From the start: every vector's policy is the start's; anew, each vector's own initialization.
    assert all(torch.equal(actor, start_actor) for actor in actors[2])
    assert not torch.equal(actors[0][0], actors[0][-1])
    # The start trains toward the middle vector, global blocks only, and leaves no snapshot in the pool.
    with open(start_dir / "job.json") as file:
        recorded = json.load(file)
    assert recorded["reference_vector"] == [0.5, 0.5] and recorded["n_local_blocks"] == 0
    assert not os.listdir(start_dir / "snapshots")
    with open(tmp_path / "shared2" / "offline" / "ref0" / "job.json") as file:
        assert json.load(file)["start_blocks"] == 2
    # The default describes its jobs as before the option existed (old run folders resume).
    with open(tmp_path / "shared0" / "offline" / "ref0" / "job.json") as file:
        assert "start_blocks" not in json.load(file)

    monkeypatch.setattr(MOSAIC, "train", train)
    run_dir = str(tmp_path / "trained")
    hip3 = HiP3("Hopper-v4", run_dir=run_dir, shared_start_blocks=3, **TINY_HIP3).learn_offline(hopper_dataset)
    per_block = TINY_HIP3["block_steps"]
    # Each snapshot's updates count its whole lineage: the start's 3 blocks (the first short by learning_starts),
    # then its vector's 2 global and its local ones, each whole (the refilled buffer is outside the budget).
    start_updates = MOSAIC.load(offline_module.finished_start(hip3._shared_start_job(hopper_dataset)), device="cpu")._n_updates
    assert 2 * per_block < start_updates < 3 * per_block
    steps = {entry.name: entry.step for entry in hip3.pool}
    assert steps["ref0-plus-0"] == start_updates + (2 + 1) * per_block
    assert steps["ref1-minus-0"] == start_updates + (2 + 2) * per_block
    # Trained toward their own vectors, the branches part.
    branches = [MOSAIC.load(io.BytesIO(e.model_bytes), device="cpu") for e in hip3.pool]
    observations = torch.as_tensor(hopper_dataset.observations[:64])
    first, last = (model.actor(observations, deterministic=True) for model in (branches[0], branches[-1]))
    assert (first - last).abs().max() > 1e-3
    # In lockstep the branches leave the same start at the same update count.
    batched = HiP3("Hopper-v4", run_dir=str(tmp_path / "batched"), shared_start_blocks=3, pool_trainer="batched", **TINY_HIP3)
    assert {entry.name: entry.step for entry in batched.learn_offline(hopper_dataset).pool} == steps
    # Run again: the finished start is not retrained; another start length in the same folder is refused.
    stamp = os.stat(os.path.join(run_dir, "offline", "start", "progress.json")).st_mtime_ns
    HiP3("Hopper-v4", run_dir=run_dir, shared_start_blocks=3, **TINY_HIP3).learn_offline(hopper_dataset)
    assert os.stat(os.path.join(run_dir, "offline", "start", "progress.json")).st_mtime_ns == stamp
    with pytest.raises(ValueError, match="other settings"):
        HiP3("Hopper-v4", run_dir=run_dir, shared_start_blocks=4, **TINY_HIP3).learn_offline(hopper_dataset)
    for bad in (-1, True, 1.5):
        with pytest.raises(ValueError, match="shared_start_blocks"):
            HiP3("Hopper-v4", shared_start_blocks=bad)
    with pytest.raises(ValueError, match="shared_start_blocks"):
        LinearScalarizationPool("Hopper-v4", shared_start_blocks=2)


def test_critics_start_at_the_datas_mean_returns(tmp_path, hopper_dataset, monkeypatch):
    # No MOSAIC gradient step: every snapshot's critics are where the option started them.
    monkeypatch.setattr(MOSAIC, "train", lambda self, gradient_steps, batch_size=64: None)
    start = {}
    for critic_init in ("zero", "data"):
        run_dir = str(tmp_path / critic_init)
        hip3 = HiP3("Hopper-v4", run_dir=run_dir, critic_init=critic_init, **TINY_HIP3).learn_offline(hopper_dataset)
        scale = hip3.objective_scale
        start[critic_init] = np.array(
            [MOSAIC.load(io.BytesIO(entry.model_bytes), device="cpu").estimate_objectives(hopper_dataset.observations)
             for entry in hip3.pool]
        )  # fmt: skip
        with open(os.path.join(run_dir, "offline", "ref0", "job.json")) as file:
            recorded = json.load(file)["mosaic_kwargs"]
    # From 0 the stage logic reads Q = 0 at -lo / (hi - lo), outside the data's range where the signals are positive.
    zero_image = [-scale.reward_bounds[0] / scale.reward_span, -scale.utility_bounds[0] / scale.utility_span]
    np.testing.assert_allclose(start["zero"], np.tile(zero_image, (len(start["zero"]), 1)), atol=0.3)
    # From the data: the average policy of the data, inside its range, as the job records it.
    data_point = scale.normalize(*recorded["initial_q"])
    assert all(0.0 < value < 1.0 for value in data_point)
    np.testing.assert_allclose(start["data"], np.tile(data_point, (len(start["data"]), 1)), atol=0.3)
    # The default describes its jobs as before the option existed (old run folders resume).
    with open(os.path.join(str(tmp_path), "zero", "offline", "ref0", "job.json")) as file:
        assert "initial_q" not in json.load(file)["mosaic_kwargs"]
    with pytest.raises(ValueError, match="critic_init must be one of"):
        HiP3("Hopper-v4", critic_init="behaviour")
    with pytest.raises(ValueError, match="critic_init"):
        LinearScalarizationPool("Hopper-v4", critic_init="data")


def test_online_arguments_are_hip3_arguments_the_offline_stage_does_not_read():
    arguments = set(inspect.signature(HiP3.__init__).parameters)
    assert hip3_module.ONLINE_ARGUMENTS <= arguments
    # The offline stage's own settings are not among them.
    assert not {"n_reference_vectors", "block_steps", "kappa", "mosaic_kwargs", "bc_steps", "offline_tau"} & (
        hip3_module.ONLINE_ARGUMENTS
    )


def test_a_held_choice_is_rewarded_with_the_discounted_return_of_its_steps_cut_at_the_episodes_end():
    choice = HeldChoice(horizon=3, gamma=0.5)
    context = np.ones(2)
    choice.hold(1, context)
    assert choice.add(1.0, episode_end=False) is None and choice.add(2.0, episode_end=False) is None
    # Three steps: 1 + 0.5 * 2 + 0.25 * 4, and nothing is held any more.
    arm, chosen_at, value = choice.add(4.0, episode_end=False)
    assert (arm, value) == (1, 3.0) and chosen_at is context and choice.arm is None
    # An episode's end closes the choice early with what it earned.
    choice.hold(0, context)
    assert choice.add(8.0, episode_end=True)[::2] == (0, 8.0)
    # Horizon 1 is Alg. 1: each step's own reward.
    one_step = HeldChoice(horizon=1, gamma=0.99)
    one_step.hold(2, context)
    assert one_step.add(-1.5, episode_end=False)[::2] == (2, -1.5)
    with pytest.raises(RuntimeError, match="hold"):
        one_step.add(1.0, episode_end=False)
    with pytest.raises(ValueError, match="bandit_horizon"):
        HeldChoice(horizon=0, gamma=0.99)
    with pytest.raises(ValueError, match="bandit_horizon"):
        HiP3("Hopper-v4", bandit_horizon=0)


class UpdateRecorder(BaseCallback):
    """Every bandit update of the online learner (arm, reward), and the learner itself."""

    def _on_training_start(self) -> None:
        self.updates: list[tuple[int, float]] = []
        update = self.model.bandit.update

        def record(arm, context, reward):
            self.updates.append((arm, reward))
            update(arm, context, reward)

        self.model.bandit.update = record

    def _on_step(self) -> bool:
        return True


def test_a_bandit_horizon_holds_each_choice_and_credits_it_with_its_return(offline_hip3, tmp_path):
    recorder = UpdateRecorder()
    horizon = 20
    offline_hip3.bandit_horizon = horizon
    try:
        offline_hip3.finetune("Hopper-v4", total_timesteps=300, callback=recorder, log_dir=str(tmp_path))
        learner = recorder.model
        buffer, start = learner.replay_buffer, offline_hip3.topk_steps
        stored = buffer.buffer_size if buffer.full else buffer.pos  # D_E holds the whole budget: no step overwritten
        rewards, dones = buffer.rewards[start:stored, 0], buffer.dones[start:stored, 0].astype(bool)
        # Replay the choices: one every `horizon` steps or at an episode's start, its return over its own steps.
        expected, arms, t = [], np.asarray(learner.chosen_arms), 0
        while t < len(rewards):
            end = t
            while end - t < horizon - 1 and not dones[end] and end + 1 < len(rewards):
                end += 1
            assert (arms[t : end + 1] == arms[t]).all()
            if end - t == horizon - 1 or dones[end]:
                expected.append((arms[t], float(np.sum(rewards[t : end + 1] * 0.99 ** np.arange(end + 1 - t)))))
            t = end + 1
        assert len(recorder.updates) == len(expected) > 1
        for (arm, value), (expected_arm, expected_value) in zip(recorder.updates, expected):
            assert arm == expected_arm and value == pytest.approx(expected_value, rel=1e-5)
        # predict() holds a choice for `horizon` calls too, and chooses afresh at an episode's start.
        obs = np.stack([gym.make("Hopper-v4").reset(seed=s)[0] for s in range(3)])
        _, (held_arms, left) = offline_hip3.predict(obs, episode_start=np.ones(3, dtype=bool))
        np.testing.assert_array_equal(left, horizon - 1)
        offline_hip3.bandit.probabilities = lambda observations: np.eye(offline_hip3.bandit.n_arms)[
            np.full(len(np.atleast_2d(observations)), offline_hip3.bandit.n_arms - 1)
        ]
        _, (still, _) = offline_hip3.predict(obs, state=(held_arms, left), episode_start=np.zeros(3, dtype=bool))
        np.testing.assert_array_equal(still, held_arms)
        _, (fresh, _) = offline_hip3.predict(obs, state=(held_arms, left), episode_start=np.ones(3, dtype=bool))
        np.testing.assert_array_equal(fresh, offline_hip3.bandit.n_arms - 1)
    finally:
        offline_hip3.bandit_horizon = 1
        if offline_hip3.bandit is not None:
            offline_hip3.bandit.__dict__.pop("probabilities", None)


def test_kept_pool_policies_act_unchanged_and_train_their_fine_tuned_copies(offline_hip3, monkeypatch, tmp_path):
    n_trained = TINY_HIP3["n_online_policies"]
    # The bandit always picks arm K - 1: the last top-K policy as the pool left it.
    monkeypatch.setattr(PolicyExpansionBandit, "select", lambda self, context: n_trained - 1)
    for key in ("keep_pool_policies", "warm_start_bandit"):
        monkeypatch.setattr(offline_hip3, key, True)
        monkeypatch.setitem(offline_hip3.config, key, True)
    offline_hip3.finetune("Hopper-v4", total_timesteps=300, log_dir=str(tmp_path))
    learner_steps = 300 - offline_hip3.topk_steps
    assert len(offline_hip3.arm_models) == 2 * n_trained and offline_hip3.bandit.n_arms == 2 * n_trained
    # Every step the frozen arm acted, its fine-tuned copy (arm 2K - 1) was trained; nothing else was.
    expected_updates = np.zeros(2 * n_trained, dtype=np.int64)
    expected_updates[-1] = TINY_HIP3["gradient_steps"] * learner_steps
    np.testing.assert_array_equal(offline_hip3.arm_updates, expected_updates)
    # The log says who acted: the kept policy, never its copy.
    logged = pd.read_csv(tmp_path / "progress.csv")
    kept_steps = logged[f"bandit/steps_arm{n_trained - 1}"].to_numpy()
    assert (np.diff(kept_steps) > 0).all() and 0 < kept_steps[-1] <= learner_steps
    assert (logged[f"bandit/steps_arm{2 * n_trained - 1}"] == 0).all()
    # The kept policy is still one of the pool's snapshots, bit for bit; its copy has moved away from it.
    frozen, trained = offline_hip3.arm_models[n_trained - 1], offline_hip3.arm_models[-1]

    def same(a, b):
        return all(torch.equal(p, q) for p, q in zip(a.policy.parameters(), b.policy.parameters()))

    assert any(same(frozen, entry.load_model(device="cpu")) for entry in offline_hip3.pool)
    # Saved and loaded, the 2K arms act as before (the kept policies included).
    offline_hip3.save(tmp_path / "hip3.zip")
    loaded = HiP3.load(tmp_path / "hip3.zip", device="cpu")
    observations = np.stack([gym.make("Hopper-v4").reset(seed=s)[0] for s in range(8)]).astype(np.float32)
    assert len(loaded.arm_models) == 2 * n_trained and isinstance(loaded.bandit, PolicyExpansionBandit)
    np.testing.assert_array_equal(loaded.bandit.probabilities(observations), offline_hip3.bandit.probabilities(observations))
    for arm in (n_trained - 1, 2 * n_trained - 1):
        np.testing.assert_array_equal(
            loaded.arm_models[arm].predict(observations, deterministic=True)[0],
            offline_hip3.arm_models[arm].predict(observations, deterministic=True)[0],
        )
    assert any(not torch.equal(a, b) for a, b in zip(trained.policy.actor.parameters(), frozen.policy.actor.parameters()))


def test_deployed_on_returns_hip3_acts_with_one_policy_everywhere_while_fine_tuning_follows_the_bandit(
    offline_hip3, monkeypatch, tmp_path
):
    n_policies = TINY_HIP3["n_online_policies"]
    for key, value in (("keep_pool_policies", True), ("warm_start_bandit", True), ("deployment_choice", "returns")):
        monkeypatch.setattr(offline_hip3, key, value)
        monkeypatch.setitem(offline_hip3.config, key, value)
    # Counts left by an earlier fine-tuning with other arms: this run's evaluations count its own arms from 0.
    offline_hip3.predicted_arm_steps = np.full(3, 1000)
    offline_hip3.finetune("Hopper-v4", total_timesteps=300, log_dir=str(tmp_path))
    bandit = offline_hip3.bandit
    assert isinstance(bandit, PolicyExpansionBandit) and bandit.deploy == "returns"
    # Every evaluation acted with one arm in all its states; the first, at the switch, with the kept policy of the
    # best selection rollout (arm 0: the top-K are in the selection's order, and no copy has a return yet).
    for record in offline_hip3.evaluations:
        assert sum(record[f"arm{arm}_steps"] > 0 for arm in range(2 * n_policies)) == 1
    assert offline_hip3.evaluations[0]["arm0_steps"] > 0
    # Now: the policy with the best deployed side, on whichever side that is, in every state.
    best = bandit.best_policy()
    deployed = best + n_policies * int(bandit.deployed_sides()[best])
    observations = np.stack([gym.make("Hopper-v4").reset(seed=s)[0] for s in range(8)]).astype(np.float32)
    before = offline_hip3.predicted_arm_steps.copy()
    actions, _ = offline_hip3.predict(observations, deterministic=True)
    np.testing.assert_array_equal(actions, offline_hip3.arm_models[deployed].predict(observations, deterministic=True)[0])
    np.testing.assert_array_equal(offline_hip3.predicted_arm_steps - before, 8 * np.eye(2 * n_policies, dtype=int)[deployed])
    # The model rollouts act as fine-tuning does: the policy bandit's choice per state, as a copy.
    chosen, acted, arm_actions = np.arange(8) % n_policies, [], offline_hip3._arm_actions

    def record_arms(obs, arms, deterministic):
        acted.append(arms)
        return arm_actions(obs, arms, deterministic)

    with monkeypatch.context() as spies:
        spies.setattr(bandit, "policy_probabilities", lambda contexts: np.eye(n_policies)[chosen])
        spies.setattr(offline_hip3, "_arm_actions", record_arms)
        offline_hip3._rollout_actions(observations)
    np.testing.assert_array_equal(acted[-1], chosen + n_policies)
    offline_hip3.save(tmp_path / "hip3.zip")
    loaded = HiP3.load(tmp_path / "hip3.zip", device="cpu")
    assert loaded.bandit.deploy == "returns"
    np.testing.assert_array_equal(loaded.predict(observations)[0], actions)
    with pytest.raises(ValueError, match="keep_pool_policies"):
        HiP3("Hopper-v4", deployment_choice="returns")
    with pytest.raises(ValueError, match="deployment_choice"):
        HiP3("Hopper-v4", keep_pool_policies=True, warm_start_bandit=True, deployment_choice="best")


def test_the_online_learner_builds_no_policy_of_its_own():
    arms = [SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [16]}, seed=seed) for seed in (0, 1)]
    env = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
    rng_state = torch.random.get_rng_state()
    learner = HierarchicalSAC(arms, env, make_bandit("linucb", 2, 3), dyna=None, buffer_size=100)
    # No network was initialized: the global RNG is where the arms left it, and SB3 acts with the first arm's policy.
    assert torch.equal(torch.random.get_rng_state(), rng_state)
    assert learner.policy is arms[0].policy and learner.policy_class is type(arms[0].policy)
    learner.select_arm(1)
    assert learner.policy is arms[1].policy and learner.critic_target is arms[1].policy.critic_target


def test_a_kept_pool_policy_acts_deterministically_and_its_copy_explores():
    frozen = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [16]}, seed=0)
    trained = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [16]}, seed=0)
    env = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
    learner = HierarchicalSAC([trained], env, make_bandit("linucb", 2, 3), dyna=None, frozen_models=[frozen], buffer_size=100)
    learner._last_obs = env.reset()
    mean_action = frozen.predict(learner._last_obs, deterministic=True)[0]
    learner.select_arm(0)
    for _ in range(3):
        action, buffer_action = learner._sample_action(learning_starts=0)
        np.testing.assert_array_equal(action, mean_action)
        np.testing.assert_allclose(buffer_action, frozen.policy.scale_action(mean_action))
    # The same weights as the copy: only how the arm acts differs.
    learner.select_arm(1)
    assert not np.allclose(learner._sample_action(learning_starts=0)[0], mean_action)


def test_held_choice_returns_cut_one_trajectory_into_the_choices_a_bandit_would_hold():
    observations = [np.full(2, float(t)) for t in range(7)]
    rewards, dones = [1.0] * 7, [False] * 4 + [True] + [False] * 2
    finished = held_choice_returns(observations, rewards, dones, horizon=3, gamma=0.5)
    # Steps 0-2 (1.75), 3-4 cut by the episode's end (1.5), 5-6 open when the trajectory stops: dropped.
    assert [(float(context[0]), value) for context, value in finished] == [(0.0, 1.75), (3.0, 1.5)]


def test_a_warm_started_bandit_first_learns_each_chosen_policys_selection_rollout(offline_hip3, monkeypatch, tmp_path):
    horizon = 5
    updates, started = [], []
    update = LinUCB.update

    def record(self, arm, context, reward):
        updates.append((bool(started), arm, reward))
        update(self, arm, context, reward)

    class Start(BaseCallback):
        def _on_training_start(self) -> None:
            started.append(True)

        def _on_step(self) -> bool:
            return True

    monkeypatch.setattr(LinUCB, "update", record)
    selected, select_arm = [], PolicyExpansionBandit.select
    monkeypatch.setattr(
        PolicyExpansionBandit, "select", lambda self, context: selected.append(select_arm(self, context)) or selected[-1]
    )
    for key, value in (("keep_pool_policies", True), ("bandit_horizon", horizon), ("warm_start_bandit", True)):
        monkeypatch.setattr(offline_hip3, key, value)
    rollouts = []
    select = offline_hip3._select_online_policies

    def select_and_keep(venv):
        chosen = select(venv)
        rollouts.extend(chosen[3])
        return chosen

    monkeypatch.setattr(offline_hip3, "_select_online_policies", select_and_keep)
    offline_hip3.finetune("Hopper-v4", total_timesteps=150, callback=Start(), log_dir=str(tmp_path))
    before = [(arm, reward) for learning, arm, reward in updates if not learning]
    expected = []
    for k, episodes in enumerate(rollouts):
        for episode in episodes:
            observations = [obs[0] for obs, *_ in episode]
            rewards, dones = [float(t[3][0]) for t in episode], [bool(t[4][0]) for t in episode]
            for _, value in held_choice_returns(observations, rewards, dones, horizon, offline_hip3.gamma):
                expected.append((k, value))
    # Each policy learns its own choices once, before the first online step.
    assert len(before) == len(expected) > 0
    assert sorted(before) == pytest.approx(sorted(expected))
    # The kept side of each policy holds its selection episodes' returns, cut at topk_horizon as the copies' are.
    n_trained, bandit = TINY_HIP3["n_online_policies"], offline_hip3.bandit
    for k, episodes in enumerate(rollouts):
        returns = [sum(float(t[3][0]) for t in episode[: offline_hip3.topk_horizon]) for episode in episodes]
        assert bandit.counts[k, 0] == len(returns) > 0
        np.testing.assert_allclose(bandit.recent[k, 0, : len(returns)], returns)
    # The kept policies never act while fine-tuning: their copies do, in the real steps and in the model rollouts
    # (whatever the deployment would choose), and their episodes are recorded.
    assert len(selected) > 0 and min(selected) >= n_trained and bandit.counts[:, 1].sum() > 0
    acting = []
    monkeypatch.setattr(offline_hip3, "_arm_actions", lambda observations, arms, deterministic: acting.append(arms))
    # Deployment would act with kept policy 0 everywhere, the policy bandit chooses policy 0: its copy acts.
    monkeypatch.setattr(offline_hip3, "_bandit_arms", lambda observations, deterministic: np.zeros(len(observations), int))
    monkeypatch.setattr(bandit, "policy_probabilities", lambda contexts: np.eye(n_trained)[np.zeros(len(contexts), int)])
    offline_hip3._rollout_actions(np.zeros((4, *offline_hip3.observation_space.shape)))
    np.testing.assert_array_equal(acting[0], n_trained)
    with pytest.raises(ValueError, match="warm_start_bandit"):
        HiP3("Hopper-v4", warm_start_bandit=True, topk_method="pareto")
    with pytest.raises(ValueError, match="warm_start_bandit"):
        HiP3("Hopper-v4", keep_pool_policies=True)


def test_an_episode_start_is_the_return_of_its_first_steps_credited_to_the_arm_that_began_it():
    start, context = EpisodeStart(horizon=3), np.zeros(2)
    # Episode 1: arm 1 begins it, arm 0 takes over; its first 3 steps count, later ones do not.
    steps = [(1, 1.0, False), (0, 2.0, False), (0, 4.0, False), (0, 8.0, False), (1, 16.0, True)]
    # Episode 2: arm 0 begins it and it ends after 2 steps.
    steps += [(0, 1.0, False), (1, 1.0, True)]
    measured = []
    for arm, reward, end in steps:
        start.begin(arm, context)
        measured.append(start.add(reward, end))
    assert [m for m in measured if m is not None] == [(1, 7.0), (0, 2.0)]
    assert measured[2] == (1, 7.0) and measured[6] == (0, 2.0)
    # Every episode is measured as it was acted: none is a deployment test.
    assert start.tested_arm is None and start.episodes == 2


def test_only_every_nth_episode_is_measured_and_it_is_a_test_of_the_arm_that_began_it():
    start, context = EpisodeStart(horizon=2, test_every=2), np.zeros(2)
    # Episodes 0 and 2 are tests of the arm that began them (through their first 2 steps), episode 1 is not measured.
    episodes = [[(1, 1.0), (1, 2.0), (1, 4.0)], [(0, 8.0), (0, 16.0)], [(0, 32.0), (0, 64.0)]]
    measured, tested = [], []
    for episode in episodes:
        for t, (arm, reward) in enumerate(episode):
            start.begin(arm, context)
            tested.append(start.tested_arm)
            measured.append(start.add(reward, t == len(episode) - 1))
    assert tested == [1, 1, None, None, None, 0, 0]
    assert [m for m in measured if m is not None] == [(1, 3.0), (0, 96.0)]
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="test_every"):
            EpisodeStart(horizon=2, test_every=bad)


def test_a_deployment_test_is_the_copy_acting_alone_and_deterministically_and_only_tests_are_recorded(
    offline_hip3, monkeypatch, tmp_path
):
    horizon, every = 8, 2
    settings = {
        "keep_pool_policies": True,
        "bandit_horizon": 3,
        "warm_start_bandit": True,
        "deployment_test_every": every,
        "topk_horizon": horizon,
    }
    for key, value in settings.items():
        monkeypatch.setattr(offline_hip3, key, value)
    n_policies = TINY_HIP3["n_online_policies"]
    acted, steps, recorded = [], [], []
    sample, add, record = HierarchicalSAC._sample_action, EpisodeStart.add, PolicyExpansionBandit.record_return

    def sample_and_compare(self, *args, **kwargs):
        deterministic = self.predict(self._last_obs, deterministic=True)[0]
        action, buffer_action = sample(self, *args, **kwargs)
        tested = self.episode_start.tested_arm
        acted.append((self.episode_start.episodes - 1, tested, self.active_arm, np.allclose(action, deterministic)))
        return action, buffer_action

    def add_and_keep(self, reward, episode_end):
        steps.append((reward, episode_end))
        return add(self, reward, episode_end)

    def record_copies(self, arm, episode_return):
        if arm >= n_policies:
            recorded.append((arm, episode_return))
        record(self, arm, episode_return)

    monkeypatch.setattr(HierarchicalSAC, "_sample_action", sample_and_compare)
    monkeypatch.setattr(EpisodeStart, "add", add_and_keep)
    monkeypatch.setattr(PolicyExpansionBandit, "record_return", record_copies)
    offline_hip3.finetune("Hopper-v4", total_timesteps=200, log_dir=str(tmp_path))
    # The episodes as acted: episode index, whether the step is among its first `horizon`, the tested arm, the actor.
    episode, t, expected = 0, 0, []
    for (index, tested, arm, deterministic), (reward, end) in zip(acted, steps, strict=True):
        assert index == episode
        if episode % every == 0 and t < horizon:
            # A test: the copy that began the episode acts alone, with its deterministic action.
            assert tested == arm >= n_policies
            assert deterministic
            if t == 0:
                expected.append([arm, 0.0, False])
            assert expected[-1][0] == arm
            expected[-1][1] += reward
            expected[-1][2] = end or t == horizon - 1
        else:
            assert tested is None
        episode, t = (episode + 1, 0) if end else (episode, t + 1)
    finished = [(arm, value) for arm, value, done in expected if done]
    assert len(finished) >= 2 and recorded == pytest.approx(finished)
    # Outside the tests the copies explore.
    assert not all(deterministic for _, tested, _, deterministic in acted if tested is None)
    # Each evaluation records which arms deployment acted with: at the switch only the kept policies (no copy has a
    # return yet), in every state of the evaluation's episodes.
    first = offline_hip3.evaluations[0]
    steps = [first[f"arm{arm}_steps"] for arm in range(2 * n_policies)]
    assert sum(steps[n_policies:]) == 0 and sum(steps) >= TINY_HIP3["n_eval_episodes"]
    assert all(f"arm{2 * n_policies - 1}_steps" in record for record in offline_hip3.evaluations)
    with pytest.raises(ValueError, match="keep_pool_policies"):
        HiP3("Hopper-v4", deployment_test_every=2)
    for bad in (-1, 1.5):
        with pytest.raises(ValueError, match="deployment_test_every"):
            HiP3("Hopper-v4", deployment_test_every=bad)
    with pytest.raises(ValueError, match="deployment_window"):
        HiP3("Hopper-v4", deployment_window=0)
