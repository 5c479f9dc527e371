"""
The d3rlpy peers: the worker's pure pieces (loaded by file path, as the venv's python runs it) and the runner's
subprocess plumbing with a fake python. Only the tests marked ``needs_venv`` use the real d3rlpy venv (``.ci/run``
builds it first).
"""

import importlib.util
import json
import os
import stat
import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from sb3_hip3.common import scores
from sb3_hip3.common.evaluation import EVALUATION_COLUMNS
from sb3_hip3.common.families import env_family
from sb3_hip3.data import DATASET_KEYS, OfflineDataset, make_dataset
from sb3_hip3.envs import NOVEL_TASK_KWARGS
from sb3_hip3.envs import novel as package_novel
from sb3_hip3.peers import d3rlpy_peer
from sb3_hip3.peers.d3rlpy_peer import (
    RECORD_COLUMNS,
    WORKER_PATH,
    d3rlpy_venv_ready,
    ensure_d3rlpy_venv,
    read_records,
    run_d3rlpy,
    venv_requirements,
)

needs_venv = pytest.mark.skipif(not d3rlpy_venv_ready(), reason="the d3rlpy venv is not built (ensure_d3rlpy_venv())")


def load_worker():
    spec = importlib.util.spec_from_file_location("d3rlpy_worker_under_test", WORKER_PATH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


worker = load_worker()


def episodes_data(seed=0):
    """Our layout with every kind of episode end: terminal, timeout, terminal+timeout, an unflagged cut, a flagless end."""
    rng = np.random.default_rng(seed)
    lengths = (4, 3, 2, 5, 3, 4)
    obs, next_obs, terminals, timeouts = [], [], [], []
    for index, length in enumerate(lengths):
        states = rng.normal(size=(length + 1, 3)).astype(np.float32)
        obs.append(states[:-1])
        next_obs.append(states[1:])
        terminal, timeout = np.zeros(length, bool), np.zeros(length, bool)
        kind = ("terminal", "timeout", "both", "cut", "terminal", "none")[index]
        terminal[-1] = kind in ("terminal", "both")
        timeout[-1] = kind in ("timeout", "both")
        terminals.append(terminal)
        timeouts.append(timeout)
    n = sum(lengths)
    return {
        "observations": np.concatenate(obs),
        "actions": rng.uniform(-1, 1, size=(n, 2)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "next_observations": np.concatenate(next_obs),
        "terminals": np.concatenate(terminals),
        "timeouts": np.concatenate(timeouts),
    }


def d3rlpy_transitions(arrays):
    """The transitions d3rlpy 2.8 makes of MDPDataset arrays (EpisodeGenerator + BasicTransitionPicker), in numpy."""
    assert not np.any(arrays["terminals"] * arrays["timeouts"]), "d3rlpy asserts this"
    ends = np.flatnonzero(arrays["terminals"] + arrays["timeouts"])
    assert ends[-1] == len(arrays["rewards"]) - 1, "rows after the last end would be dropped"
    rows = {"observations": [], "actions": [], "rewards": [], "next_observations": [], "terminals": []}
    start = 0
    for end in ends:
        terminated = bool(arrays["terminals"][end])
        n_transitions = end + 1 - start if terminated else end - start
        for index in range(start, start + n_transitions):
            is_terminal = terminated and index == end
            rows["observations"].append(arrays["observations"][index])
            rows["actions"].append(arrays["actions"][index])
            rows["rewards"].append(arrays["rewards"][index])
            next_observation = (
                arrays["observations"][index + 1] if not is_terminal else np.zeros_like(arrays["observations"][index])
            )
            rows["next_observations"].append(next_observation)
            rows["terminals"].append(is_terminal)
        start = end + 1
    return {key: np.array(value) for key, value in rows.items()}


def test_copies_match_the_package():
    assert worker.DATASET_KEYS == DATASET_KEYS
    assert worker.RECORD_COLUMNS == RECORD_COLUMNS == EVALUATION_COLUMNS
    assert worker.REFERENCE_RETURNS == scores.REFERENCE_RETURNS
    for env_id in ("Hopper-v4", "HalfCheetahNovel-v4", "walker2d", "Walker2d-v4"):
        assert worker.env_family(env_id) == env_family(env_id)
        for value in (-50.0, 0.0, 1234.5):
            assert worker.normalized_score(env_id, value) == pytest.approx(scores.normalized_score(env_id, value))
    with pytest.raises(ValueError, match="Unknown env family"):
        worker.env_family("Ant-v4")


def test_make_record_is_evaluation_callbacks_record():
    record = worker.make_record(500, [10.0, 30.0], "Hopper-v4")
    assert tuple(record) == RECORD_COLUMNS
    assert record == {
        "online_steps": 500,
        "return": 20.0,
        "return_std": 10.0,
        "normalized_score": pytest.approx(scores.normalized_score("Hopper-v4", 20.0)),
    }


def test_records_csv_round_trip_is_exact_and_atomic(tmp_path):
    path = tmp_path / "out" / "evaluations.csv"
    records = [worker.make_record(step, [1 / 3 + step, 2 / 7], "HalfCheetah-v4") for step in (0, 250, 500)]
    worker.write_records_csv(path, records[:1])
    worker.write_records_csv(path, records)  # replaces the file
    assert read_records(path) == records
    assert isinstance(read_records(path)[0]["online_steps"], int)
    assert os.listdir(path.parent) == ["evaluations.csv"]
    path.write_text("step,return\n0,1.0\n")
    with pytest.raises(ValueError, match="expected the columns"):
        read_records(path)


def test_load_npz_reads_our_format(tmp_path):
    data = episodes_data()
    path = OfflineDataset(**data, metadata={"env_id": "Hopper-v4"}).save(tmp_path / "data.npz")
    loaded = worker.load_npz(path)
    assert sorted(loaded) == sorted(worker.DATASET_KEYS)
    for key, value in data.items():
        np.testing.assert_array_equal(loaded[key], value)
    np.savez(tmp_path / "bad.npz", observations=data["observations"])
    with pytest.raises(ValueError, match="missing dataset key"):
        worker.load_npz(tmp_path / "bad.npz")


def test_episode_ends_marks_flags_cuts_and_the_last_row():
    data = episodes_data()
    ends = worker.episode_ends(data)
    assert np.flatnonzero(ends).tolist() == [3, 6, 8, 13, 16, 20]  # the cut after row 13 has no flag


def test_to_d3rlpy_arrays_keeps_every_transition():
    data = episodes_data()
    arrays = worker.to_d3rlpy_arrays(data)
    assert set(arrays) == {"observations", "actions", "rewards", "terminals", "timeouts"}
    assert all(value.dtype == np.float32 for value in arrays.values())
    # Three episodes end without termination (timeout, cut, no flag at the end) and get a padding row each.
    assert len(arrays["rewards"]) == len(data["rewards"]) + 3
    transitions = d3rlpy_transitions(arrays)
    n = len(data["rewards"])
    assert len(transitions["rewards"]) == n
    for key in ("observations", "actions", "rewards"):
        np.testing.assert_array_equal(transitions[key], data[key])
    terminal = data["terminals"]  # terminal + timeout counts as a termination
    np.testing.assert_array_equal(transitions["terminals"], terminal)
    np.testing.assert_array_equal(transitions["next_observations"][~terminal], data["next_observations"][~terminal])


def test_to_d3rlpy_arrays_on_generated_hopper_data():
    dataset = make_dataset("Hopper-v4", "random", 300, seed=0)
    arrays = worker.to_d3rlpy_arrays(dataset.to_dict())
    transitions = d3rlpy_transitions(arrays)
    assert len(transitions["rewards"]) == len(dataset)
    np.testing.assert_array_equal(transitions["rewards"], dataset.rewards)
    live = ~dataset.terminals
    np.testing.assert_array_equal(transitions["next_observations"][live], dataset.next_observations[live])


def test_novel_envs_from_the_file_match_the_package(monkeypatch):
    module = worker.load_novel_module()
    assert module is not package_novel and module.__file__ == package_novel.__file__  # the same file, not the package
    assert module.NOVEL_TASK_KWARGS == NOVEL_TASK_KWARGS
    for env_id in module.NOVEL_ENV_IDS.values():
        monkeypatch.delitem(gym.registry, env_id)  # restored after the test
    worker.register_novel_envs(module)
    assert gym.spec("HopperNovel-v4").entry_point is module.HopperNovelEnv
    assert gym.spec("Walker2dNovel-v4").max_episode_steps == 1000
    env = worker.make_env("HopperNovel-v4")
    assert env.unwrapped.model.opt.gravity[2] == pytest.approx(-11.5)
    assert worker.update_start_step(env) == 1000


class CountingEnv(gym.Env):
    """Reward = the first action component, three steps per episode."""

    observation_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
    action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.full(1, self.t, np.float32), float(action[0]), self.t == 3, False, {}


def test_evaluate_and_update_start_step():
    env = CountingEnv()
    assert worker.evaluate(lambda obs: np.array([0.5]), env, 2) == [1.5, 1.5]
    assert worker.update_start_step(env) == worker.MIN_UPDATE_START_STEP  # no spec
    assert worker.update_start_step(gym.make("Hopper-v4", max_episode_steps=1600)) == 1600


# ====================================================================== the runner, with a fake python


def fake_python(tmp_path, body):
    """An executable that takes the worker's command line (``-I worker.py --algo ...``) and runs ``body``."""
    path = tmp_path / "fake-python"
    code = f"""\
        #!{sys.executable}
        import argparse, json, os, sys, time
        sys.path.insert(0, {str(WORKER_PATH.parent)!r})
        import d3rlpy_worker as worker
        assert sys.argv[1:3] == ["-I", {str(WORKER_PATH)!r}]
        args = worker.parse_args(sys.argv[3:])
        json.dump({{"argv": sys.argv[1:], "threads": os.environ.get("OMP_NUM_THREADS")}}, open(args.out_csv + ".json", "w"))
        """
    path.write_text(textwrap.dedent(code) + textwrap.dedent(body))
    path.chmod(path.stat().st_mode | stat.S_IXUSR)
    return str(path)


WRITE_ALL = """\
    steps = sorted({0, *range(args.eval_freq, args.online_steps + 1, args.eval_freq), args.online_steps})
    print("fake worker ran")
    worker.write_records_csv(args.out_csv, [worker.make_record(s, [float(s)], args.env_id) for s in steps])
"""

RUN_KWARGS = dict(
    algo="iql",
    dataset_path="data.npz",
    env_id="Hopper-v4",
    task_env_id="HopperNovel-v4",
    offline_steps=7,
    online_steps=500,
    eval_freq=200,
    n_eval_episodes=2,
    seed=3,
)


def test_run_d3rlpy_returns_the_workers_records(tmp_path):
    out_csv = tmp_path / "job" / "evaluations.csv"
    python = fake_python(tmp_path, WRITE_ALL)
    records = run_d3rlpy(**RUN_KWARGS, out_csv=out_csv, python=python, updates_per_step=5, hidden_sizes=(64, 32))
    assert [record["online_steps"] for record in records] == [0, 200, 400, 500]
    assert records[-1]["return"] == 500.0
    assert records[-1]["normalized_score"] == pytest.approx(scores.normalized_score("Hopper-v4", 500.0))
    sent = json.load(open(str(out_csv) + ".json"))
    assert sent["threads"] == "1"
    args = worker.parse_args(sent["argv"][2:])
    assert (args.algo, args.env_id, args.task_env_id, args.seed) == ("iql", "Hopper-v4", "HopperNovel-v4", 3)
    assert (args.offline_steps, args.online_steps, args.eval_freq, args.n_eval_episodes) == (7, 500, 200, 2)
    assert (args.updates_per_step, args.hidden_sizes) == (5, [64, 32])
    assert os.path.isabs(args.dataset) and args.log_dir == str(tmp_path / "job" / "d3rlpy_logs")
    assert "fake worker ran" in (tmp_path / "job" / "evaluations.log").read_text()


def test_run_d3rlpy_failure_raises_with_the_log_tail(tmp_path):
    python = fake_python(tmp_path, "print('something broke: high <= 0'); sys.exit(3)\n")
    with pytest.raises(RuntimeError, match=r"(?s)exit code 3.*something broke: high <= 0"):
        run_d3rlpy(**RUN_KWARGS, out_csv=tmp_path / "evaluations.csv", python=python)


def test_run_d3rlpy_timeout_raises(tmp_path):
    python = fake_python(tmp_path, "print('started', flush=True); time.sleep(30)\n")
    with pytest.raises(RuntimeError, match=r"(?s)timed out after 1.*started"):
        run_d3rlpy(**RUN_KWARGS, out_csv=tmp_path / "evaluations.csv", python=python, timeout=1)


def test_run_d3rlpy_rejects_an_incomplete_or_stale_csv(tmp_path):
    out_csv = tmp_path / "evaluations.csv"
    partial = "worker.write_records_csv(args.out_csv, [worker.make_record(0, [1.0], args.env_id)])\n"
    with pytest.raises(RuntimeError, match="last online_steps 0, expected 500"):
        run_d3rlpy(**RUN_KWARGS, out_csv=out_csv, python=fake_python(tmp_path, partial))
    worker.write_records_csv(out_csv, [worker.make_record(500, [1.0], "Hopper-v4")])  # a finished earlier run
    with pytest.raises(RuntimeError, match="last online_steps None"):
        run_d3rlpy(**RUN_KWARGS, out_csv=out_csv, python=fake_python(tmp_path, "pass\n"))


def test_run_d3rlpy_checks_its_arguments(tmp_path):
    with pytest.raises(ValueError, match="Unknown d3rlpy algorithm"):
        run_d3rlpy(**{**RUN_KWARGS, "algo": "cql"}, out_csv=tmp_path / "e.csv", python="unused")
    with pytest.raises(ValueError, match="offline_steps must be at least 1"):
        run_d3rlpy(**{**RUN_KWARGS, "offline_steps": 0}, out_csv=tmp_path / "e.csv", python="unused")


# ====================================================================== building the venv, without pip


def fake_build(calls, fail_at=None):
    def run_logged(command, log_path, what):
        calls.append(what)
        if fail_at is not None and fail_at in what:
            raise RuntimeError(f"{what} failed")
        if command[1:3] == ["-m", "venv"]:
            python = command[3] / "bin" / "python"
            python.parent.mkdir(parents=True)
            python.write_text("")
        if command[1] == "-c":
            json.dump({"d3rlpy": "2.8.1"}, open(command[-1], "w"))

    return run_logged


def test_ensure_d3rlpy_venv_builds_once_and_atomically(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(d3rlpy_peer, "_run_logged", fake_build(calls))
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)  # an unfinished earlier build: no marker
    (venv / "leftover").write_text("")
    python = ensure_d3rlpy_venv(venv)
    assert python == str(venv / "bin" / "python")
    assert calls[0] == "Creating the d3rlpy venv" and len(calls) == 4
    assert not (venv / "leftover").exists() and d3rlpy_venv_ready(venv)
    marker = json.load(open(venv / "sb3_hip3-ready.json"))
    assert marker["requirements"] == venv_requirements() and marker["requirements"][0] == "torch==2.13.0"
    assert sorted(os.listdir(tmp_path)) == [".venv.lock", "venv"]  # no temporary folder left
    assert ensure_d3rlpy_venv(venv) == python and len(calls) == 4  # ready: nothing rebuilt

    marker["requirements"] = ["d3rlpy==2.7.0"]
    json.dump(marker, open(venv / "sb3_hip3-ready.json", "w"))
    assert not d3rlpy_venv_ready(venv)
    ensure_d3rlpy_venv(venv)
    assert len(calls) == 8 and d3rlpy_venv_ready(venv)


def test_ensure_d3rlpy_venv_failure_leaves_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(d3rlpy_peer, "_run_logged", fake_build([], fail_at="Installing d3rlpy"))
    with pytest.raises(RuntimeError, match="Installing d3rlpy"):
        ensure_d3rlpy_venv(tmp_path / "venv")
    assert sorted(os.listdir(tmp_path)) == [".venv.lock"]


def test_run_logged_reports_the_log_tail(tmp_path):
    with pytest.raises(RuntimeError, match=r"(?s)Checking failed \(exit code 2\).*no such thing"):
        d3rlpy_peer._run_logged(
            [sys.executable, "-c", "import sys; print('no such thing'); sys.exit(2)"], tmp_path / "log", "Checking"
        )


# ====================================================================== the real venv (skipped where it is not built)


@needs_venv
@pytest.mark.slow
@pytest.mark.parametrize("algo", ["calql", "iql"])
def test_real_d3rlpy_run(tmp_path, algo):
    path = make_dataset("Hopper-v4", "random", 500, seed=0).save(tmp_path / "hopper.npz")
    records = run_d3rlpy(
        algo,
        path,
        "Hopper-v4",
        "HopperNovel-v4",
        offline_steps=20,
        online_steps=40,
        eval_freq=20,
        n_eval_episodes=1,
        seed=0,
        out_csv=tmp_path / "evaluations.csv",
        timeout=300,
        hidden_sizes=(16, 16),
    )
    assert [record["online_steps"] for record in records] == [0, 20, 40]
    for record in records:
        assert np.isfinite(record["return"]) and record["return_std"] == 0.0
        assert record["normalized_score"] == pytest.approx(scores.normalized_score("Hopper-v4", record["return"]))
    assert "(500 transitions" in (tmp_path / "evaluations.log").read_text()
