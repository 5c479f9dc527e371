"""What a new user hits at the edges: SAC's own arguments, the public names, file modes, shape errors."""

import io
import os
import re
import shlex
from pathlib import Path

import numpy as np
import pytest
import tomllib

import sb3_hip3
from sb3_hip3.common.io import atomic_path
from sb3_hip3.envs.tradeoff import OneStepTradeoffEnv
from sb3_hip3.hip3.pool import ParetoPool, PoolEntry
from sb3_hip3.mosaic import MOSAIC
from sb3_hip3.peers import d3rlpy_worker

ROOT = Path(__file__).resolve().parents[1]


def test_public_names():
    from sb3_hip3 import HiP3, LinUCB, ParetoPool

    assert {"HiP3", "ParetoPool", "LinUCB", "MOSAIC"} <= set(sb3_hip3.__all__)
    assert HiP3.__module__ == "sb3_hip3.hip3.hip3" and ParetoPool.__name__ == "ParetoPool" and LinUCB.__name__ == "LinUCB"


def test_mosaic_takes_every_sac_argument_or_says_why_not():
    model = MOSAIC("MlpPolicy", OneStepTradeoffEnv(), optimize_memory_usage=False, n_steps=1, device="cpu")
    assert model.n_steps == 1
    with pytest.raises(ValueError, match="optimize_memory_usage=True"):
        MOSAIC("MlpPolicy", OneStepTradeoffEnv(), optimize_memory_usage=True, device="cpu")
    with pytest.raises(ValueError, match=r"n_steps=3.*u_hat"):
        MOSAIC("MlpPolicy", OneStepTradeoffEnv(), n_steps=3, device="cpu")


def test_atomic_writes_keep_the_umask_mode(tmp_path):
    previous = os.umask(0o022)
    try:
        with atomic_path(tmp_path / "a.txt") as tmp:
            tmp.write_text("x")
        model = MOSAIC("MlpPolicy", OneStepTradeoffEnv(), device="cpu")
        buffer = io.BytesIO()
        model.save(buffer)
        entry = PoolEntry("p", np.zeros(2), np.array([0.5, 0.5]), 0, buffer.getvalue())
        ParetoPool([entry]).save(tmp_path / "pool.zip")
        d3rlpy_worker.write_records_csv(tmp_path / "evaluations.csv", [])
    finally:
        os.umask(previous)
    for name in ("a.txt", "pool.zip", "evaluations.csv"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o644, name
    # A failed write leaves neither the file nor its temporary.
    with pytest.raises(RuntimeError), atomic_path(tmp_path / "b.txt") as tmp:
        tmp.write_text("half")
        raise RuntimeError("interrupted")
    assert sorted(os.listdir(tmp_path)) == ["a.txt", "evaluations.csv", "pool.zip"]


def test_readme_set_up_installs_what_the_test_command_needs():
    readme = (ROOT / "README.md").read_text()
    set_up = re.search(r"\*\*Set up and run\*\*.*?```bash\n(.*?)\n```", readme, re.S).group(1)
    test = re.search(r"\*\*Test:\*\*.*?```bash\n(.*?)\n```", readme, re.S).group(1).strip()
    extras = set()
    for command in set_up.split("&&"):
        words = shlex.split(command)
        if words[:2] == ["pip", "install"] and "-e" in words:
            extras |= set(re.findall(r"\[(.*)\]", words[words.index("-e") + 1])[0].split(","))
    optional = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    installed = {re.split(r"[<>=\[ ]", requirement)[0] for extra in extras for requirement in optional[extra]}
    assert shlex.split(test)[:3] == ["python", "-m", "pytest"] and "pytest" in installed
    # CI runs exactly the README's test command.
    assert (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1] == test


def test_the_cli_refuses_an_online_task_the_pool_cannot_act_in_before_any_work(tmp_path, capsys):
    from sb3_hip3.train import main

    with pytest.raises(SystemExit) as exit_info:
        main(["--algo", "hip3", "--env", "Hopper-v4", "--online-env", "HalfCheetah-v4", "-f", str(tmp_path)])
    assert exit_info.value.code == 2
    assert "does not fit --env Hopper-v4" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"ent_coef": 0.1}, "ent_coef must be 'auto'"),
        ({"ent_coef": "auto_x"}, "ent_coef must be 'auto'"),
        ({"tau_a": 0.9, "tau_b": 0.1}, "tau_a"),
    ],
)
def test_hip3_refuses_bad_arguments_when_constructed(kwargs, message, tmp_path):
    from sb3_hip3 import HiP3

    with pytest.raises(ValueError, match=message):
        HiP3("Hopper-v4", run_dir=str(tmp_path), **kwargs)


def test_a_truncated_dataset_is_an_error_naming_the_file_and_the_cli_says_it_in_one_line(tmp_path, capsys):
    from conftest import as_offline_dataset, hopper_random_transitions

    from sb3_hip3.data import load_dataset
    from sb3_hip3.train import main

    path = tmp_path / "hopper-random.npz"
    as_offline_dataset(hopper_random_transitions(200, seed=0)).save(path)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"hopper-random\.npz: not a readable \.npz dataset"):
        load_dataset(path)
    code = main(["--algo", "hip3", "--env", "Hopper-v4", "--dataset", str(path), "-f", str(tmp_path / "logs")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: ") and "hopper-random.npz" in err and "Traceback" not in err
    missing = main(["--algo", "hip3", "--env", "Hopper-v4", "--dataset", str(tmp_path / "none.npz"), "-f", str(tmp_path)])
    assert missing == 2 and "none.npz" in capsys.readouterr().err


def test_a_mosaic_policy_exported_as_sac_loads_with_sb3_and_acts_the_same(tmp_path):
    from stable_baselines3 import SAC

    model = MOSAIC("MlpPolicy", OneStepTradeoffEnv(), learning_starts=32, batch_size=32, seed=0, device="cpu")
    model.learn(100)
    model.to_sac().save(tmp_path / "policy.zip")
    loaded = SAC.load(tmp_path / "policy.zip", device="cpu")
    observations = np.random.default_rng(0).uniform(-1, 1, (16, 1)).astype(np.float32)
    np.testing.assert_array_equal(
        loaded.predict(observations, deterministic=True)[0], model.predict(observations, deterministic=True)[0]
    )
    # The temperature is in reward units, as SAC measures it.
    alpha = float(np.exp(loaded.log_ent_coef.item()))
    assert alpha == pytest.approx(float(np.exp(model.log_ent_coef.item())) * model.reward_scale(), rel=1e-5)


def test_a_pool_policy_loads_onto_the_real_float64_env(tmp_path):
    import gymnasium as gym
    from gymnasium import spaces

    real = gym.make("HopperNovel-v4")
    assert real.observation_space.dtype == np.float64

    class Float32Hopper(gym.Wrapper):
        # What ModelEnvVecEnv offers: the task's observations as float32.
        def __init__(self, env):
            super().__init__(env)
            low, high = (bound.astype(np.float32) for bound in (env.observation_space.low, env.observation_space.high))
            self.observation_space = spaces.Box(low, high, dtype=np.float32)

        def reset(self, **kwargs):
            obs, info = self.env.reset(**kwargs)
            return obs.astype(np.float32), {**info, "uncertainty": 0.0}

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            return obs.astype(np.float32), reward, terminated, truncated, {**info, "uncertainty": 0.0}

    model = MOSAIC("MlpPolicy", Float32Hopper(gym.make("Hopper-v4")), learning_starts=16, batch_size=16, device="cpu")
    assert model.observation_space.dtype == np.float32
    model.save(tmp_path / "policy.zip")
    loaded = MOSAIC.load(tmp_path / "policy.zip", env=real, device="cpu")
    obs = loaded.get_env().reset()
    assert obs.dtype == np.float32
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


def test_building_or_loading_a_hip3_without_a_run_folder_leaves_no_folder(tmp_path, monkeypatch):
    import tempfile

    from sb3_hip3 import HiP3

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    hip3 = HiP3("Hopper-v4", n_jobs=1, seed=0, device="cpu")
    hip3.save(tmp_path / "empty.zip")
    HiP3.load(tmp_path / "empty.zip", device="cpu")
    assert sorted(os.listdir(tmp_path)) == ["empty.zip"]
    assert hip3.run_dir.startswith(str(tmp_path)) and os.path.isdir(hip3.run_dir)
