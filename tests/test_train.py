import os

import numpy as np
import pandas as pd
import pytest
import torch as th
import yaml
from matplotlib import image
from stable_baselines3 import SAC

from sb3_hip3.baselines import MBPO, MOPO, MOPO_CONFIGS, LinearScalarizationPool
from sb3_hip3.data import load_dataset
from sb3_hip3.dynamics import ProbabilisticEnsemble
from sb3_hip3.hip3 import HiP3, ParetoPool
from sb3_hip3.train import main, resolve_dataset


def read_png(path):
    with open(path, "rb") as file:
        assert file.read(8) == b"\x89PNG\r\n\x1a\n"
    return image.imread(path)


@pytest.fixture(autouse=True)
def one_torch_thread():
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


@pytest.fixture(scope="module")
def smoke_data_dir(tmp_path_factory) -> str:
    """A data dir holding the smoke-size hopper-random.npz, generated once for the baselines' runs."""
    data_dir = str(tmp_path_factory.mktemp("data"))
    resolve_dataset("random", "Hopper-v4", "smoke", data_dir, seed=0, verbose=0)
    return data_dir


def smoke_run(algo: str, log_folder: str, data_dir: str) -> tuple[str, dict]:
    """Run ``algo`` on Hopper-v4's random data with the novel task online; returns its folder and config.yml."""
    argv = ["--algo", algo, "--env", "Hopper-v4", "--dataset", "random", "--online-env", "HopperNovel-v4"]
    argv += ["--preset", "smoke", "-f", log_folder, "--data-dir", data_dir, "--n-jobs", "1", "-v", "0"]
    assert main(argv) == 0
    folder = os.path.join(log_folder, algo, "Hopper-v4_1")
    evaluations = pd.read_csv(os.path.join(folder, "evaluations.csv"))
    assert {"online_steps", "return", "normalized_score"} <= set(evaluations.columns)
    # The whole online budget (the pools' first evaluation comes after their top-K rollouts).
    assert evaluations["online_steps"].is_monotonic_increasing and evaluations["online_steps"].iloc[-1] == 300
    assert read_png(os.path.join(folder, "learning_curve.png")).shape[0] > 100
    with open(os.path.join(folder, "config.yml")) as file:
        config = yaml.safe_load(file)
    assert config["args"]["algo"] == algo and config["hyperparams"]["n_timesteps"] == 300
    return folder, config


@pytest.mark.slow
def test_hip3_smoke_run_writes_every_artifact(tmp_path, capsys):
    log_folder, data_dir = str(tmp_path / "logs"), str(tmp_path / "data")
    argv = ["--algo", "hip3", "--env", "Hopper-v4", "--dataset", "random", "--online-env", "HopperNovel-v4"]
    argv += ["--preset", "smoke", "-f", log_folder, "--data-dir", data_dir, "--n-jobs", "1", "-v", "0"]
    assert main(argv) == 0
    folder = os.path.join(log_folder, "hip3", "Hopper-v4_1")
    for name in ("config.yml", "pool.zip", "hip3.zip", "evaluations.csv", "pareto_front.png", "learning_curve.png"):
        assert os.path.exists(os.path.join(folder, name)), name
    assert os.path.exists(os.path.join(data_dir, "hopper-random.npz"))
    evaluations = pd.read_csv(os.path.join(folder, "evaluations.csv"))
    assert {"online_steps", "return", "normalized_score"} <= set(evaluations.columns)
    assert evaluations["online_steps"].iloc[-1] == 300
    for picture in ("pareto_front.png", "learning_curve.png", "bandit_heatmap.png"):
        assert read_png(os.path.join(folder, picture)).shape[0] > 100
    assert len(ParetoPool.load(os.path.join(folder, "pool.zip"))) == 4
    policies = sorted(os.listdir(os.path.join(folder, "policies")))
    assert policies == ["policy-0.zip", "policy-1.zip"]
    observations = load_dataset(os.path.join(data_dir, "hopper-random.npz")).observations[:8]
    hip3 = HiP3.load(os.path.join(folder, "hip3.zip"))
    assert hip3.predict(observations)[0].shape == (8, 3)
    # The fine-tuned policies are plain SB3 SAC zips that act as the fine-tuned policies do.
    for policy, arm in zip(policies, hip3.arm_models):
        sac = SAC.load(os.path.join(folder, "policies", policy), device="cpu")
        np.testing.assert_array_equal(
            sac.predict(observations, deterministic=True)[0], arm.predict(observations, deterministic=True)[0]
        )
    # SB3 logs of both stages.
    assert os.path.exists(os.path.join(folder, "online", "progress.csv"))
    assert os.path.exists(os.path.join(folder, "offline", "ref0", "logs", "progress.csv"))
    assert "Final normalized score" in capsys.readouterr().out


@pytest.mark.slow
def test_mbpo_smoke_run_learns_online_only(tmp_path, capsys):
    data_dir = str(tmp_path / "data")
    folder, config = smoke_run("mbpo", str(tmp_path / "logs"), data_dir)
    assert not os.path.exists(data_dir)  # MBPO takes no dataset
    assert pd.read_csv(os.path.join(folder, "evaluations.csv"))["online_steps"].tolist() == [0, 150, 300]
    assert config["hyperparams"]["rollout_schedule"] == [20, 100, 1, 15]
    model = MBPO.load(os.path.join(folder, "mbpo.zip"), device="cpu")
    assert model.num_timesteps == 300 and model.ensemble is not None
    progress = pd.read_csv(os.path.join(folder, "progress.csv"))
    assert progress["model/epochs"].notna().any()  # the model was fitted online
    assert "Final normalized score" in capsys.readouterr().out


@pytest.mark.slow
def test_mopo_mbpo_smoke_run_goes_offline_then_online(tmp_path, smoke_data_dir):
    folder, config = smoke_run("mopo_mbpo", str(tmp_path / "logs"), smoke_data_dir)
    hyperparams = config["hyperparams"]
    # MOPO's (h, lambda) for hopper-random, recorded in config.yml.
    assert (hyperparams["offline_rollout_length"], hyperparams["penalty_coef"]) == MOPO_CONFIGS[("hopper", "random")]
    mopo = MOPO.load(os.path.join(folder, "mopo.zip"), device="cpu")
    assert mopo.penalty_coef == 1.0
    assert mopo.num_timesteps == hyperparams["offline_updates"] * hyperparams["offline_rollout_batch_size"]
    model = MBPO.load(os.path.join(folder, "mopo_mbpo.zip"), device="cpu")
    assert model.num_timesteps == 300 and model.learning_starts == 0
    ProbabilisticEnsemble.load(os.path.join(folder, "ensemble.pt"), device="cpu")
    # The first evaluation is the offline MOPO policy's.
    assert pd.read_csv(os.path.join(folder, "evaluations.csv"))["online_steps"].tolist() == [0, 150, 300]
    for stage in ("offline", "online"):
        assert os.path.exists(os.path.join(folder, stage, "progress.csv")), stage


def test_mopo_mbpo_without_a_mopo_config_is_a_usage_error(tmp_path, smoke_data_dir, capsys):
    dataset = load_dataset(os.path.join(smoke_data_dir, "hopper-random.npz"))
    dataset.metadata = {}
    path = str(tmp_path / "unknown-kind.npz")
    dataset.save(path)
    argv = ["--algo", "mopo_mbpo", "--env", "Hopper-v4", "--dataset", path, "--preset", "smoke"]
    assert main([*argv, "-f", str(tmp_path / "logs"), "-v", "0"]) == 2
    assert "penalty_coef" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "logs" / "mopo_mbpo")


@pytest.mark.slow
def test_ls_pool_smoke_run_writes_the_pool_artifacts(tmp_path, smoke_data_dir):
    folder, config = smoke_run("ls_pool", str(tmp_path / "logs"), smoke_data_dir)
    assert config["hyperparams"]["penalties"] == [0.0, 5.0]
    for picture in ("pareto_front.png", "bandit_heatmap.png"):
        assert read_png(os.path.join(folder, picture)).shape[0] > 100
    pool = ParetoPool.load(os.path.join(folder, "pool.zip"))
    assert len(pool) == 4 and isinstance(pool[0].load_model("cpu", SAC), SAC)
    assert LinearScalarizationPool.load(os.path.join(folder, "ls_pool.zip"), device="cpu").penalties == (0.0, 5.0)
    policies = sorted(os.listdir(os.path.join(folder, "policies")))
    assert policies == ["policy-0.zip", "policy-1.zip"]
    SAC.load(os.path.join(folder, "policies", policies[0]), device="cpu")
    assert os.path.exists(os.path.join(folder, "online", "progress.csv"))
    assert os.path.exists(os.path.join(folder, "offline", "ref1", "logs", "progress.csv"))


def test_unknown_env_id_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--env", "NoSuchEnv-v0", "-f", str(tmp_path)])
    assert exit_info.value.code == 2
    assert "unknown env id 'NoSuchEnv-v0'" in capsys.readouterr().err


def test_second_run_gets_its_own_folder(tmp_path):
    argv = ["--algo", "sac", "--env", "Hopper-v4", "--preset", "smoke", "-n", "120", "-f", str(tmp_path), "-v", "0"]
    assert main(argv) == 0 and main(argv) == 0
    assert sorted(os.listdir(tmp_path / "sac")) == ["Hopper-v4_1", "Hopper-v4_2"]
    assert pd.read_csv(tmp_path / "sac" / "Hopper-v4_2" / "evaluations.csv")["online_steps"].iloc[-1] == 120
