"""Tests of sb3_hip3.data: the dataset container, the loaders of every format, D4RL's recipe and the CLI."""

import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3 import SAC

from sb3_hip3.data import DATASET_KEYS, OfflineDataset, from_d4rl, load_dataset, make_dataset
from sb3_hip3.data import generate as generate_module
from sb3_hip3.data.__main__ import main

ENV_ID = "Pendulum-v1"  # Box spaces, actions in [-2, 2] (so SB3's [-1, 1] rescaling shows), 200-step episodes
SMALL_SAC = {"policy_kwargs": {"net_arch": [32, 32]}, "batch_size": 32, "buffer_size": 5_000}
FAST_RECIPE = {
    "eval_freq": 200,
    "n_eval_episodes": 1,
    "learning_starts": 100,
    "checkpoint_freq": 200,
    "sac_kwargs": SMALL_SAC,
}


def _random_dataset(n_rows: int = 50, obs_dim: int = 3, action_dim: int = 1, seed: int = 0, **metadata) -> OfflineDataset:
    rng = np.random.default_rng(seed)
    terminals = rng.random(n_rows) < 0.1
    timeouts = ~terminals & (rng.random(n_rows) < 0.1)
    return OfflineDataset(
        observations=rng.normal(size=(n_rows, obs_dim)).astype(np.float32),
        actions=rng.uniform(-2, 2, size=(n_rows, action_dim)).astype(np.float32),
        rewards=rng.normal(size=n_rows).astype(np.float32),
        next_observations=rng.normal(size=(n_rows, obs_dim)).astype(np.float32),
        terminals=terminals,
        timeouts=timeouts,
        metadata=metadata,
    )


def _assert_same_arrays(actual: OfflineDataset, expected: dict) -> None:
    for key in DATASET_KEYS:
        assert getattr(actual, key).dtype == (np.bool_ if key in ("terminals", "timeouts") else np.float32), key
        np.testing.assert_array_equal(getattr(actual, key), expected[key], err_msg=key)


def _episodes(lengths: list[int], ends: list[str]) -> dict[str, np.ndarray]:
    """D4RL-style arrays whose observations encode (episode, step) as (1000 * episode + step, -step)."""
    rows: dict[str, list] = {key: [] for key in ("observations", "actions", "rewards", "terminals", "timeouts")}
    for episode, (length, end) in enumerate(zip(lengths, ends)):
        for step in range(length):
            rows["observations"].append([1000.0 * episode + step, -float(step)])
            rows["actions"].append([0.01 * step])
            rows["rewards"].append(float(episode + step))
            last = step == length - 1
            rows["terminals"].append(last and end == "terminal")
            rows["timeouts"].append(last and end == "timeout")
    return {
        "observations": np.asarray(rows["observations"], dtype=np.float32),
        "actions": np.asarray(rows["actions"], dtype=np.float32),
        "rewards": np.asarray(rows["rewards"], dtype=np.float32),
        "terminals": np.asarray(rows["terminals"], dtype=np.float32),  # D4RL stores terminals as floats
        "timeouts": np.asarray(rows["timeouts"], dtype=bool),
    }


def _write_hdf5(path: Path, arrays: dict[str, np.ndarray]) -> None:
    h5py = pytest.importorskip("h5py")
    with h5py.File(path, "w") as file:
        for key, value in arrays.items():
            file.create_dataset(key, data=value)
        file.create_dataset("infos/qpos", data=np.zeros((len(arrays["rewards"]), 2)))


# --------------------------------------------------------------------------------------------------------- container


def test_npz_round_trip_is_exact(tmp_path):
    dataset = _random_dataset(env_id=ENV_ID, kind="random", nested={"a": [1, 2.5, None], "b": "x"}, seed=3)
    path = dataset.save(tmp_path / "data.npz")
    assert sorted(os.listdir(tmp_path)) == ["data.npz"]  # no temporary file left behind
    for loaded in (load_dataset(path), OfflineDataset.load(path)):
        _assert_same_arrays(loaded, dataset.to_dict())
        assert loaded.metadata == dataset.metadata
    with np.load(path) as archive:
        assert sorted(archive.files) == sorted((*DATASET_KEYS, "metadata"))
        assert json.loads(str(archive["metadata"]))["nested"] == {"a": [1, 2.5, None], "b": "x"}


def test_save_is_atomic(tmp_path, monkeypatch):
    path = _random_dataset(seed=1).save(tmp_path / "data.npz")
    before = path.read_bytes()

    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", fail)
    with pytest.raises(OSError, match="disk full"):
        _random_dataset(seed=2).save(path)
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["data.npz"]


def test_metadata_must_be_json():
    with pytest.raises(ValueError, match="metadata"):
        _random_dataset(bad=object())


def test_episodes_subset_and_concatenate():
    dataset = OfflineDataset(
        observations=np.zeros((6, 2)),
        actions=np.zeros((6, 1)),
        rewards=np.arange(6),
        next_observations=np.zeros((6, 2)),
        terminals=[0, 1, 0, 0, 0, 0],
        timeouts=[0, 0, 0, 1, 0, 0],
    )
    assert len(dataset) == 6 and dataset.obs_dim == 2 and dataset.action_dim == 1
    assert dataset.n_episodes == 3  # the last row always ends an episode
    np.testing.assert_array_equal(dataset.episode_returns(), [0 + 1, 2 + 3, 4 + 5])
    np.testing.assert_array_equal(dataset.episode_lengths(), [2, 2, 2])
    np.testing.assert_array_equal(dataset.subset([4, 5]).rewards, [4, 5])

    head = dataset.subset(slice(0, 3))  # ends inside an episode
    both = OfflineDataset.concatenate(head, dataset, metadata={"kind": "mix"})
    assert len(both) == 9 and both.metadata == {"kind": "mix"}
    assert both.timeouts[2] and not both.terminals[2]  # the first part's cut episode does not run into the second
    np.testing.assert_array_equal(both.episode_returns(), [1, 2, 1, 5, 9])
    assert head.concatenate(dataset).metadata == {"parts": [{}, {}]}
    with pytest.raises(ValueError, match="obs_dim"):
        dataset.concatenate(_random_dataset(obs_dim=5))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d.pop("rewards"), r"Missing dataset key\(s\) \['rewards'\]; keys found: \['actions', 'next_obs"),
        (
            lambda d: d.__setitem__("rewards", np.r_[d["rewards"][:-1], np.nan]),
            "'rewards' has non-finite values .* in 1 of 50 rows",
        ),
        (
            lambda d: d.__setitem__("actions", d["actions"][:-2]),
            "'observations' and 'actions' have different lengths: 50 != 48",
        ),
        (lambda d: d.__setitem__("rewards", d["rewards"][:, None]), "'rewards' must have 1 dimension"),
        (
            lambda d: d.__setitem__("next_observations", d["next_observations"][:, :2]),
            "'next_observations' have different widths",
        ),
        (lambda d: d.__setitem__("terminals", np.full(50, 0.5)), "'terminals' must hold booleans or 0/1"),
        (lambda d: d.__setitem__("observations", np.full((50, 3), 1e39)), "'observations' has non-finite values"),
    ],
)
def test_invalid_datasets_name_the_key(change, message):
    data = _random_dataset().to_dict()
    change(data)
    with pytest.raises(ValueError, match=message):
        OfflineDataset.from_dict(data)


def test_spaces_are_checked(tmp_path):
    path = _random_dataset(obs_dim=4).save(tmp_path / "wide.npz")
    message = r"'observations' has rows of shape \(4,\), but the observation space has shape \(3,\)"
    with pytest.raises(ValueError, match=message):
        load_dataset(path, env_id=ENV_ID)
    dataset = _random_dataset()
    dataset.check_spaces(*_pendulum_spaces())  # actions drawn in [-2, 2]
    assert dataset.action_space == _pendulum_spaces()[1]
    with pytest.raises(ValueError, match=r"'actions' has rows of shape \(1,\), but the action space has shape \(2,\)"):
        dataset.check_spaces(action_space=spaces.Box(-1, 1, (2,)))
    data = dataset.to_dict()
    data["actions"] = data["actions"] * 1.01
    with pytest.raises(ValueError, match="'actions' leaves the action space bounds"):
        OfflineDataset.from_dict(data, action_space=_pendulum_spaces()[1])


def _pendulum_spaces():
    env = gym.make(ENV_ID)
    env.close()
    return env.observation_space, env.action_space


# ----------------------------------------------------------------------------------------------------------- loaders


def test_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"missing\.npz"):
        load_dataset(tmp_path / "missing.npz")
    (tmp_path / "notes.txt").write_text("not a dataset")
    with pytest.raises(ValueError, match=r"notes\.txt: unknown dataset format"):
        load_dataset(tmp_path / "notes.txt")
    np.savez(tmp_path / "partial.npz", observations=np.zeros((3, 2)), rewards=np.zeros(3))
    with pytest.raises(ValueError, match=r"partial\.npz: Missing dataset key.*keys found: \['observations', 'rewards'\]"):
        load_dataset(tmp_path / "partial.npz")
    (tmp_path / "folder").mkdir()
    with pytest.raises(ValueError, match="not a Minari dataset"):
        load_dataset(tmp_path / "folder")


def test_d4rl_hdf5_with_next_observations(tmp_path):
    arrays = _episodes([4, 3, 5], ["terminal", "timeout", "none"])
    arrays["next_observations"] = arrays["observations"] + 0.5
    _write_hdf5(tmp_path / "d4rl.hdf5", arrays)
    dataset = load_dataset(tmp_path / "d4rl.hdf5")
    expected = dict(arrays, timeouts=arrays["timeouts"].copy())
    expected["timeouts"][-1] = True  # the file's last row ends the last episode
    _assert_same_arrays(dataset, expected)
    assert dataset.metadata["format"] == "d4rl-hdf5" and dataset.metadata["dropped_rows"] == 0
    assert dataset.n_episodes == 3


def test_d4rl_hdf5_without_next_observations_never_crosses_episodes(tmp_path):
    lengths, ends = [4, 1, 3, 5, 2], ["terminal", "timeout", "timeout", "terminal", "none"]
    arrays = _episodes(lengths, ends)
    _write_hdf5(tmp_path / "d4rl.hdf5", arrays)
    dataset = load_dataset(tmp_path / "d4rl.hdf5")

    # Each episode loses its last row (successor unknown); the 1-row episode disappears.
    assert len(dataset) == sum(lengths) - len(lengths)
    assert dataset.metadata["dropped_rows"] == len(lengths)
    episode_of = np.floor(dataset.observations[:, 0] / 1000)
    np.testing.assert_array_equal(np.floor(dataset.next_observations[:, 0] / 1000), episode_of)
    np.testing.assert_array_equal(dataset.next_observations[:, 0], dataset.observations[:, 0] + 1)  # true successors
    np.testing.assert_array_equal(dataset.next_observations[:, 1], dataset.observations[:, 1] - 1)
    assert not dataset.terminals.any()
    # The row before each dropped row now ends its episode.
    np.testing.assert_array_equal(dataset.episode_lengths(), [3, 2, 4, 1])
    np.testing.assert_array_equal(np.flatnonzero(dataset.timeouts), np.cumsum([3, 2, 4, 1]) - 1)
    kept = np.ones(sum(lengths), bool)
    kept[np.cumsum(lengths) - 1] = False
    np.testing.assert_array_equal(dataset.actions, arrays["actions"][kept])
    np.testing.assert_array_equal(dataset.rewards, arrays["rewards"][kept])

    with_terminals = load_dataset(tmp_path / "d4rl.hdf5", keep_terminal_rows=True)
    assert len(with_terminals) == len(dataset) + 2
    terminal_rows = np.flatnonzero(with_terminals.terminals)
    np.testing.assert_array_equal(with_terminals.observations[terminal_rows, 0], [3, 3004])
    np.testing.assert_array_equal(with_terminals.next_observations[terminal_rows], with_terminals.observations[terminal_rows])
    inside = ~with_terminals.episode_ends()
    np.testing.assert_array_equal(with_terminals.next_observations[inside, 0], with_terminals.observations[inside, 0] + 1)


def test_d4rl_missing_keys(tmp_path):
    arrays = _episodes([3], ["timeout"])
    del arrays["timeouts"]
    _write_hdf5(tmp_path / "old.hdf5", arrays)
    with pytest.raises(ValueError, match=r"old\.hdf5: not a D4RL hdf5 file, missing key\(s\) \['timeouts'\]; keys found: \["):
        load_dataset(tmp_path / "old.hdf5")
    with pytest.raises(ValueError, match="'timeouts'"):
        from_d4rl(arrays)


MINARI_INFO = {
    "algorithm_name": "uniform",
    "author": "tests",
    "author_email": "tests@example.com",
    "code_permalink": "tests/test_data.py",
    "description": "test data",
}


@pytest.fixture
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def _minari_episodes():
    rng = np.random.default_rng(0)
    episodes = []
    for length, end in zip([5, 3, 4], ["terminal", "truncated", "none"]):
        episodes.append(
            {
                "observations": rng.normal(size=(length + 1, 3)).astype(np.float32),
                "actions": rng.uniform(-2, 2, size=(length, 1)).astype(np.float32),
                "rewards": rng.normal(size=length),
                "terminations": np.arange(length) == length - 1 if end == "terminal" else np.zeros(length, bool),
                "truncations": np.arange(length) == length - 1 if end == "truncated" else np.zeros(length, bool),
            }
        )
    return episodes


def _flat_minari(episodes) -> dict[str, np.ndarray]:
    timeouts = [episode["truncations"].copy() for episode in episodes]
    for flags, episode in zip(timeouts, episodes):
        flags[-1] |= not episode["terminations"][-1]  # every episode ends, even one Minari flags neither way
    return {
        "observations": np.concatenate([episode["observations"][:-1] for episode in episodes]),
        "actions": np.concatenate([episode["actions"] for episode in episodes]),
        "rewards": np.concatenate([episode["rewards"] for episode in episodes]).astype(np.float32),
        "next_observations": np.concatenate([episode["observations"][1:] for episode in episodes]),
        "terminals": np.concatenate([episode["terminations"] for episode in episodes]),
        "timeouts": np.concatenate(timeouts),
    }


def test_minari_dataset_round_trip(minari_root, monkeypatch):
    minari = pytest.importorskip("minari")
    from minari.data_collector import EpisodeBuffer

    episodes = _minari_episodes()
    buffers = [
        EpisodeBuffer(
            id=index,
            observations=list(episode["observations"]),
            actions=list(episode["actions"]),
            rewards=list(episode["rewards"]),
            terminations=list(episode["terminations"]),
            truncations=list(episode["truncations"]),
            infos={},
        )
        for index, episode in enumerate(episodes)
    ]
    minari.create_dataset_from_buffers("test/pendulum-v0", buffers, env=ENV_ID, eval_env=ENV_ID, **MINARI_INFO)
    folder = minari_root / "test" / "pendulum-v0"
    assert (folder / "data" / "main_data.hdf5").is_file()

    def no_download(*args, **kwargs):
        raise AssertionError("load_dataset tried to download")

    monkeypatch.setattr(minari.storage.hosting, "download_dataset", no_download)
    expected = _flat_minari(episodes)
    for source in (folder, folder / "data", folder / "data" / "main_data.hdf5", "test/pendulum-v0"):
        dataset = load_dataset(source, env_id=ENV_ID)
        _assert_same_arrays(dataset, expected)
        assert dataset.metadata["env_id"] == ENV_ID and dataset.metadata["minari_id"] == "test/pendulum-v0"
        assert dataset.n_episodes == 3
    with pytest.raises(FileNotFoundError, match="not/here-v0"):
        load_dataset("not/here-v0")


# minari's DataCollector.close removes its TemporaryDirectory by hand, which then warns when collected.
@pytest.mark.filterwarnings("ignore:Implicitly cleaning up:ResourceWarning")
def test_minari_data_collector(minari_root):
    minari = pytest.importorskip("minari")
    pytest.importorskip("jax")  # minari's DataCollector needs minari[create]
    env = minari.DataCollector(gym.make(ENV_ID, max_episode_steps=20))
    env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(50):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    env.create_dataset("test/collected-v0", eval_env=ENV_ID, **MINARI_INFO)
    env.close()
    expected = minari.load_dataset("test/collected-v0")
    dataset = load_dataset("test/collected-v0", env_id=ENV_ID)
    assert len(dataset) == expected.total_steps
    np.testing.assert_array_equal(dataset.episode_lengths(), [len(episode) for episode in expected.iterate_episodes()])
    first = next(expected.iterate_episodes())
    np.testing.assert_array_equal(dataset.observations[:20], first.observations[:-1].astype(np.float32))
    np.testing.assert_array_equal(dataset.next_observations[:20], first.observations[1:].astype(np.float32))


# ---------------------------------------------------------------------------------------------------- make_dataset


def test_random_data_is_deterministic_per_seed():
    sac_kwargs = {"policy_kwargs": {"net_arch": [32, 32]}}
    first = make_dataset(ENV_ID, "random", 250, seed=0, sac_kwargs=sac_kwargs)
    assert sac_kwargs == {"policy_kwargs": {"net_arch": [32, 32]}}  # SB3 adds use_sde to what it is given
    again = make_dataset(ENV_ID, "random", 250, seed=0, sac_kwargs=sac_kwargs)
    other = make_dataset(ENV_ID, "random", 250, seed=1, sac_kwargs=sac_kwargs)
    _assert_same_arrays(again, first.to_dict())
    assert not np.array_equal(first.actions, other.actions)
    assert len(first) == 250 and first.n_episodes == 2  # one 200-step episode, then the cut one
    assert first.timeouts[199] and first.timeouts[-1] and not first.terminals.any()
    inside = ~first.episode_ends()
    np.testing.assert_array_equal(first.next_observations[:-1][inside[:-1]], first.observations[1:][inside[:-1]])
    first.check_spaces(*_pendulum_spaces())
    assert first.metadata["kind"] == "random" and first.metadata["seed"] == 0 and first.metadata["size"] == 250
    assert first.metadata["behaviour_episodes"] == 1
    assert first.metadata["behaviour_return"] == pytest.approx(first.episode_returns()[0])


def test_bad_arguments():
    with pytest.raises(ValueError, match="Unknown dataset kind 'mediocre'"):
        make_dataset(ENV_ID, "mediocre", 10)
    with pytest.raises(ValueError, match="pass target_return="):
        make_dataset(ENV_ID, "medium", 10)
    with pytest.raises(ValueError, match="Unknown or unavailable gymnasium env id 'NoSuchEnv-v0'"):
        make_dataset("NoSuchEnv-v0", "random", 10)
    with pytest.raises(ValueError, match="size=None"):
        make_dataset(ENV_ID, "medium", None)


@pytest.fixture(scope="module")
def medium_cache(tmp_path_factory):
    """A behaviour run that reaches its (easy) medium target at the first evaluation, at step 200."""
    cache = tmp_path_factory.mktemp("cache")
    kwargs = {"target_return": -1e9, "cache_dir": cache, **FAST_RECIPE}
    replay = make_dataset(ENV_ID, "medium-replay", None, **kwargs)
    medium = make_dataset(ENV_ID, "medium", 300, **kwargs)
    return cache, kwargs, replay, medium


def test_medium_and_medium_replay(medium_cache):
    cache, kwargs, replay, medium = medium_cache
    assert replay.metadata["stop_step"] == medium.metadata["stop_step"] == 200
    assert len(replay) == 200  # every SAC step up to the stop
    replay.check_spaces(*_pendulum_spaces())  # within [-2, 2] ...
    assert np.abs(replay.actions).max() > 1.0  # ... and in env units, not SB3's [-1, 1] buffer scale
    inside = ~replay.episode_ends()[:-1]
    np.testing.assert_array_equal(replay.next_observations[:-1][inside], replay.observations[1:][inside])
    assert replay.timeouts[-1]
    assert len(medium) == 300 and medium.metadata["reached_target"]
    progress = json.loads((cache / "behaviour" / f"{ENV_ID}-seed0" / "progress.json").read_text())
    assert progress["medium"]["step"] == 200 and progress["checkpoint_step"] == progress["steps_done"] == 200

    last_150 = make_dataset(ENV_ID, "medium-replay", 150, **kwargs)  # the FIFO tail of the same buffer
    _assert_same_arrays(last_150, replay.subset(slice(50, None)).to_dict())
    assert last_150.metadata["replay_transitions"] == 200


def test_cache_hit_does_not_train(medium_cache, monkeypatch):
    cache, kwargs, _, medium = medium_cache

    def forbidden(*args, **kwargs):
        raise AssertionError("trained or loaded a policy on a cache hit")

    monkeypatch.setattr(SAC, "learn", forbidden)
    monkeypatch.setattr(SAC, "load", forbidden)
    monkeypatch.setattr(SAC, "__init__", forbidden)
    assert (cache / f"{ENV_ID}-medium-300-seed0.npz").is_file()
    cached = make_dataset(ENV_ID, "medium", 300, **kwargs)
    _assert_same_arrays(cached, medium.to_dict())
    assert cached.metadata == medium.metadata


class _Interrupted(Exception):
    pass


def _spy_on_learn(monkeypatch) -> list[int]:
    steps: list[int] = []
    learn = SAC.learn

    def spy(self, total_timesteps, *args, **kwargs):
        steps.append(total_timesteps)
        return learn(self, total_timesteps, *args, **kwargs)

    monkeypatch.setattr(SAC, "learn", spy)
    return steps


def test_interrupted_training_resumes_from_the_checkpoint(tmp_path, monkeypatch):
    kwargs = {"expert_steps": 400, **FAST_RECIPE, "eval_freq": 100}
    run_dir = tmp_path / "behaviour" / f"{ENV_ID}-seed0"
    evaluate = generate_module._BehaviourRun._evaluate

    def interrupted_at_300(self, model, env):
        if model.num_timesteps == 300:
            raise _Interrupted
        return evaluate(self, model, env)

    with monkeypatch.context() as patch:
        patch.setattr(generate_module._BehaviourRun, "_evaluate", interrupted_at_300)
        with pytest.raises(_Interrupted):
            make_dataset(ENV_ID, "expert", 100, cache_dir=tmp_path, **kwargs)
    progress = json.loads((run_dir / "progress.json").read_text())
    assert progress["checkpoint"] == "checkpoint-200" and progress["checkpoint_step"] == progress["steps_done"] == 200
    assert [evaluation["step"] for evaluation in progress["evaluations"]] == [100, 200]
    assert progress["expert"] is None

    learned = _spy_on_learn(monkeypatch)
    loaded: list[str] = []
    load = SAC.load

    def load_spy(path, *args, **kwargs):
        loaded.append(f"{Path(path).parent.name}/{Path(path).name}")
        return load(path, *args, **kwargs)

    monkeypatch.setattr(SAC, "load", load_spy)
    expert = make_dataset(ENV_ID, "expert", 100, cache_dir=tmp_path, **kwargs)
    assert loaded[0] == "checkpoint-200/model.zip"
    assert sum(learned) == 200  # only the steps after the checkpoint
    progress = json.loads((run_dir / "progress.json").read_text())
    assert progress["checkpoint_step"] == progress["steps_done"] == 400
    assert [evaluation["step"] for evaluation in progress["evaluations"]] == [100, 200, 300, 400]
    assert progress["expert"]["step"] == 400 and not progress["expert"]["reached_target"]
    assert sorted(path.name for path in run_dir.glob("checkpoint-*")) == ["checkpoint-400"]
    assert expert.metadata["stop_step"] == 400 and len(expert) == 100

    # The interruption leaves no trace: a run straight through gives the same evaluations and data.
    straight = make_dataset(ENV_ID, "expert", 100, cache_dir=tmp_path / "straight", **kwargs)
    _assert_same_arrays(straight, expert.to_dict())
    straight_progress = json.loads((tmp_path / "straight" / "behaviour" / f"{ENV_ID}-seed0" / "progress.json").read_text())
    assert straight_progress["evaluations"] == progress["evaluations"]


def test_larger_budget_trains_on(tmp_path, monkeypatch):
    kwargs = {"cache_dir": tmp_path, **FAST_RECIPE}  # checkpoints at 200, 400 ...
    short = make_dataset(ENV_ID, "expert", 100, expert_steps=300, **kwargs)
    assert short.metadata["stop_step"] == 300
    learned = _spy_on_learn(monkeypatch)
    with pytest.warns(UserWarning, match="made with other parameters; rebuilding"):
        longer = make_dataset(ENV_ID, "expert", 100, expert_steps=500, **kwargs)
    assert sum(learned) == 300  # from the checkpoint at 200
    assert longer.metadata["stop_step"] == 500
    straight = make_dataset(ENV_ID, "expert", 100, expert_steps=500, **{**kwargs, "cache_dir": tmp_path / "straight"})
    _assert_same_arrays(straight, longer.to_dict())
    with pytest.warns(UserWarning, match="rebuilding"), pytest.raises(ValueError, match=r"other parameters \(eval_freq\)"):
        make_dataset(ENV_ID, "expert", 100, expert_steps=500, **{**kwargs, "eval_freq": 300})


def test_medium_expert_is_medium_then_expert():
    kwargs = {"target_return": -1e9, "expert_target_return": -1e9, **FAST_RECIPE}
    mixed = make_dataset(ENV_ID, "medium-expert", 120, **kwargs)
    assert len(mixed) == 240 and mixed.metadata["kind"] == "medium-expert"
    assert mixed.timeouts[119]  # the medium part's cut episode ends before the expert part
    assert mixed.metadata["parts"]["medium"]["kind"] == "medium"
    assert mixed.metadata["parts"]["expert"]["kind"] == "expert"


# ------------------------------------------------------------------------------------------------------------ CLI


def test_cli_writes_a_loadable_file(tmp_path, capsys):
    out = tmp_path / "pendulum-random.npz"
    assert main(["--env", ENV_ID, "--kind", "random", "--size", "120", "--out", str(out), "--seed", "3", "--no-progress"]) == 0
    dataset = load_dataset(out, env_id=ENV_ID)
    assert len(dataset) == 120 and dataset.metadata["seed"] == 3
    assert "120 transitions, 1 episodes" in capsys.readouterr().out


def test_cli_unknown_env_exits_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--env", "NoSuchEnv-v0", "--kind", "random", "--size", "10", "--out", str(tmp_path / "x.npz")])
    assert exit_info.value.code == 2
    assert "Unknown or unavailable gymnasium env id 'NoSuchEnv-v0'" in capsys.readouterr().err
    result = subprocess.run(
        [sys.executable, "-m", "sb3_hip3.data", "--env", "NoSuchEnv-v0", "--kind", "random", "--size", "10", "--out", "x.npz"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        check=False,
    )
    assert result.returncode == 2
    assert "NoSuchEnv-v0" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "x.npz").exists()
