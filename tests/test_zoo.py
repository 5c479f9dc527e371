"""rl-zoo3 integration: the model as a gymnasium env and ``zoo_configs/train.py`` driving rl-zoo3's own training."""

import argparse
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml
from conftest import hopper_random_transitions
from gymnasium.utils.env_checker import check_env
from stable_baselines3 import SAC

from sb3_hip3 import MOSAIC, ModelEnvVecEnv, OfflineDataset, ProbabilisticEnsemble, get_termination_fn, load_dataset
from sb3_hip3.dynamics.model_gym_env import MODEL_ENV_ID, ModelGymEnv
from sb3_hip3.hyperparameters import load_hyperparams

REPO = Path(__file__).resolve().parents[1]
ZOO_TRAIN = REPO / "zoo_configs" / "train.py"


@pytest.fixture(scope="module")
def model_files(tmp_path_factory) -> tuple[Path, Path]:
    """A tiny Hopper dataset and a 2-member ensemble fitted to it for two epochs, on disk."""
    folder = tmp_path_factory.mktemp("model")
    data = hopper_random_transitions(300, seed=0)
    timeouts = np.zeros(len(data["rewards"]), dtype=bool)
    timeouts[-1] = True
    dataset_path = OfflineDataset(**data, timeouts=timeouts).save(folder / "hopper-tiny.npz")
    env = gym.make("Hopper-v4")
    ensemble = ProbabilisticEnsemble(
        env.observation_space, env.action_space, n_models=2, n_elites=2, hidden_sizes=(16, 16), seed=0, device="cpu"
    )
    ensemble.fit(data, max_epochs=2)
    ensemble.save(folder / "ensemble.pt")
    return folder / "ensemble.pt", dataset_path


def make_model_env(model_files, **kwargs) -> gym.Env:
    ensemble_path, dataset_path = model_files
    return gym.make(MODEL_ENV_ID, ensemble_path=ensemble_path, dataset_path=dataset_path, device="cpu", **kwargs)


# The model's observation space is the env's, unbounded like every MuJoCo observation space.
@pytest.mark.filterwarnings("ignore:.*A Box observation space (minimum|maximum) value is")
def test_model_gym_env_passes_gymnasium_checks(model_files):
    env = make_model_env(model_files, env_id="Hopper-v4", horizon=5, seed=0)
    assert isinstance(env.unwrapped, ModelGymEnv)
    check_env(env.unwrapped, skip_render_check=True)


def test_model_gym_env_is_the_vec_env_with_one_rollout(model_files):
    env = make_model_env(model_files, horizon=3, seed=1)
    vec_env = ModelEnvVecEnv(
        ProbabilisticEnsemble.load(model_files[0], device="cpu"),
        load_dataset(model_files[1]).observations,
        horizon=3,
        n_envs=1,
        seed=1,
    )
    obs, info = env.reset()
    np.testing.assert_array_equal(obs, vec_env.reset()[0])
    assert info == {}
    rng = np.random.default_rng(0)
    for step in range(1, 7):
        action = rng.uniform(-1, 1, size=3).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        vec_obs, vec_rewards, vec_dones, vec_infos = vec_env.step(action[None])
        assert reward == pytest.approx(float(vec_rewards[0]))
        assert info["uncertainty"] == pytest.approx(vec_infos[0]["uncertainty"]) and info["uncertainty"] >= 0
        assert not terminated  # no env_id: no termination function
        assert truncated == (step % 3 == 0) == bool(vec_dones[0])
        if truncated:
            # The last state of the rollout, not the start state the VecEnv has already moved on to.
            np.testing.assert_array_equal(obs, vec_infos[0]["terminal_observation"])
            assert set(info) == {"uncertainty"}
            np.testing.assert_array_equal(env.reset()[0], vec_env.reset()[0])
        else:
            np.testing.assert_array_equal(obs, vec_obs[0])


def test_model_gym_env_terminates_by_the_family_function(model_files):
    env = make_model_env(model_files, env_id="Hopper-v4", horizon=5, seed=0)
    model_env = env.unwrapped.model_env
    assert model_env.termination_fn is get_termination_fn("Hopper-v4")
    # A termination function that always fires: the episode ends at once as terminated, not truncated.
    model_env.termination_fn = lambda obs, actions, next_obs: np.ones(len(obs), dtype=bool)
    env.reset()
    _, _, terminated, truncated, info = env.step(env.action_space.sample())
    assert terminated and not truncated and set(info) == {"uncertainty"}


def test_model_gym_envs_share_one_loaded_ensemble(model_files):
    first, second = make_model_env(model_files), make_model_env(model_files)
    assert first.unwrapped.model_env.ensemble is second.unwrapped.model_env.ensemble


def run_zoo(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    command = [sys.executable, str(ZOO_TRAIN), *args, "-f", str(cwd / "logs"), "--seed", "0", "--num-threads", "1"]
    result = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


def test_zoo_trains_sac_on_a_novel_task(tmp_path):
    run_zoo(["--algo", "sac", "--env", "HopperNovel-v4", "-n", "200"], tmp_path)
    run_dir = tmp_path / "logs" / "sac" / "HopperNovel-v4_1"
    model = SAC.load(run_dir / "HopperNovel-v4.zip", device="cpu")
    action, _ = model.predict(np.zeros(11, dtype=np.float32), deterministic=True)
    assert action.shape == (3,)
    config = yaml.unsafe_load((run_dir / "HopperNovel-v4" / "config.yml").read_text())
    assert config["learning_starts"] == 10_000 and config["policy_kwargs"] == "dict(net_arch=[256, 256])"


def test_zoo_trains_mosaic_in_the_model(tmp_path, model_files):
    ensemble_path, dataset_path = model_files
    env_kwargs = [f"ensemble_path:{str(ensemble_path)!r}", f"dataset_path:{str(dataset_path)!r}", "device:'cpu'"]
    run_zoo(["--algo", "mosaic", "--env", MODEL_ENV_ID, "-n", "200", "--env-kwargs", *env_kwargs], tmp_path)
    run_dir = tmp_path / "logs" / "mosaic" / "sb3_hip3-ModelEnv-v0_1"
    model = MOSAIC.load(run_dir / "sb3_hip3-ModelEnv-v0.zip", device="cpu")
    assert model.num_timesteps >= 200 and model.constraint_threshold == -0.999
    action, _ = model.predict(np.zeros(11, dtype=np.float32), deterministic=True)
    assert action.shape == (3,)
    config = yaml.unsafe_load((run_dir / "sb3_hip3-ModelEnv-v0" / "config.yml").read_text())
    # mosaic.yml's Hopper values in rl-zoo3's terms, the command line's paths merged into the file's env kwargs.
    assert config["n_envs"] == 50
    assert config["env_kwargs"] == {
        "ensemble_path": str(ensemble_path),
        "dataset_path": str(dataset_path),
        "device": "cpu",
        "env_id": "Hopper-v4",
        "horizon": 5,
        "seed": 0,
    }
    assert "rollout_length" not in config and "ensemble_kwargs" not in config
    # rl-zoo3's enjoy, through zoo_configs/enjoy.py, loads the mosaic run and plays it in the model env.
    enjoy = [sys.executable, str(ZOO_TRAIN.parent / "enjoy.py"), "--algo", "mosaic", "--env", MODEL_ENV_ID]
    enjoy += ["-f", str(tmp_path / "logs"), "--exp-id", "1", "-n", "20", "--no-render", "--device", "cpu"]
    result = subprocess.run(enjoy, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "Loading" in result.stdout or "mosaic" in result.stdout.lower()


def test_rl_zoo_reads_sac_yml_directly():
    """Without the wrapper, rl-zoo3 reads hyperparams/sac.yml for the novel ids (the paper preset)."""
    from rl_zoo3.exp_manager import ExperimentManager

    manager = ExperimentManager(
        argparse.Namespace(), "sac", "Walker2dNovel-v4", "unused", config=str(REPO / "hyperparams" / "sac.yml")
    )
    hyperparams, _ = manager.read_hyperparameters()
    assert hyperparams["learning_starts"] == 10_000 and hyperparams["n_timesteps"] == 100_000


def test_zoo_block_translation():
    spec = importlib.util.spec_from_file_location("zoo_train", ZOO_TRAIN)
    assert spec is not None and spec.loader is not None
    zoo_train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(zoo_train)
    zoo_hyperparams = zoo_train.zoo_hyperparams

    block = zoo_hyperparams(
        "mosaic",
        MODEL_ENV_ID,
        load_hyperparams("mosaic", MODEL_ENV_ID, "smoke", overrides={"reward_bounds": (-1.0, 1.0)}, parse=False),
        {"horizon": 2, "ensemble_path": "e.pt"},
    )
    assert block["n_envs"] == 10 and block["reward_bounds"] == [-1.0, 1.0]
    assert block["env_kwargs"]["horizon"] == 2 and block["env_kwargs"]["ensemble_path"] == "e.pt"
    assert block["policy_kwargs"] == "dict(net_arch=[32, 32])"
    sac_block = zoo_hyperparams("sac", "Hopper-v4", load_hyperparams("sac", "Hopper-v4", parse=False), {})
    assert "env_kwargs" not in sac_block and sac_block["learning_starts"] == 10_000
