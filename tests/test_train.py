import os

import pandas as pd
import pytest
from matplotlib import image

from sb3_hip3.data import load_dataset
from sb3_hip3.hip3 import HiP3, ParetoPool
from sb3_hip3.mosaic import MOSAIC
from sb3_hip3.train import main


def read_png(path):
    with open(path, "rb") as file:
        assert file.read(8) == b"\x89PNG\r\n\x1a\n"
    return image.imread(path)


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
    MOSAIC.load(os.path.join(folder, "policies", policies[0]))
    observations = load_dataset(os.path.join(data_dir, "hopper-random.npz")).observations[:8]
    assert HiP3.load(os.path.join(folder, "hip3.zip")).predict(observations)[0].shape == (8, 3)
    # SB3 logs of both stages.
    assert os.path.exists(os.path.join(folder, "online", "progress.csv"))
    assert os.path.exists(os.path.join(folder, "offline", "ref0", "logs", "progress.csv"))
    assert "Final normalized score" in capsys.readouterr().out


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
