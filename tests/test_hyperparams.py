import inspect
from pathlib import Path

import pytest
import yaml
from torch import nn

from sb3_hip3.common import hyperparams as hp
from sb3_hip3.common.hyperparams import HIP3_KEYS, PRESETS, base_env_id, load_hyperparams, parse_kwargs
from sb3_hip3.mosaic import MOSAIC

REPO_HYPERPARAMS = Path(__file__).resolve().parents[1] / "hyperparams"
BASE_ENVS = ("Hopper-v4", "HalfCheetah-v4", "Walker2d-v4")
NOVEL_ENVS = ("HopperNovel-v4", "HalfCheetahNovel-v4", "Walker2dNovel-v4")


def shipped(algo: str) -> dict:
    with open(REPO_HYPERPARAMS / f"{algo}.yml") as file:
        return yaml.safe_load(file)


def write_yaml(path: Path, content: dict) -> Path:
    path.write_text(yaml.safe_dump(content))
    return path


def test_files_are_found_in_the_checkout():
    assert hp.default_hyperparams_dir().resolve() == REPO_HYPERPARAMS
    for algo in ("hip3", "mosaic", "sac"):
        assert (REPO_HYPERPARAMS / f"{algo}.yml").is_file()


def test_paper_block_is_table_6():
    paper = shipped("hip3")["paper"]
    # Table 6(a)
    assert paper["policy_kwargs"] == "dict(net_arch=[256, 256])"
    assert paper["offline_rollout_batch_size"] == 50
    assert paper["n_reference_vectors"] == 5
    assert (paper["tau_a"], paper["tau_b"]) == (0.1, 0.9)
    assert paper["constraint_threshold"] == -0.999  # literal Table 6 value, see the comment in the file
    assert paper["n_offline_policies"] == 100
    assert (paper["learning_rate"], paper["gamma"], paper["tau"], paper["batch_size"]) == (3e-4, 0.99, 5e-3, 256)
    assert paper["ent_coef"] == "auto"
    # Environment steps 5 x (180K + 2 x 10K), one policy per local block and side.
    n, tg, tl, te = (paper[key] for key in ("n_reference_vectors", "n_global_blocks", "n_local_blocks", "block_steps"))
    assert (tg * te, tl * te, n * (tg + 2 * tl) * te) == (180_000, 10_000, 1_000_000)
    assert n * 2 * tl == paper["n_offline_policies"]
    # Table 6(b)
    assert paper["n_timesteps"] == 100 * 1000
    assert paper["online_rollout_length"] == 1
    assert paper["online_rollout_batch_size"] == 50_000
    assert paper["model_train_freq"] == 500
    assert paper["model_retain_epochs"] == 5
    assert paper["n_online_policies"] == 5
    assert paper["bandit"] == "linucb"


@pytest.mark.parametrize(
    "env_id, rollout_length, updates_per_step", [("Hopper-v4", 5, 15), ("HalfCheetah-v4", 3, 15), ("Walker2d-v4", 1, 20)]
)
def test_env_blocks_merge_the_paper_block(env_id, rollout_length, updates_per_step):
    params = load_hyperparams("hip3", env_id)
    assert params["offline_rollout_length"] == rollout_length
    assert params["gradient_steps"] == updates_per_step
    paper = shipped("hip3")["paper"]
    assert {key: params[key] for key in ("tau_a", "tau_b", "kappa", "real_ratio")} == {
        key: paper[key] for key in ("tau_a", "tau_b", "kappa", "real_ratio")
    }
    assert load_hyperparams("mosaic", env_id)["rollout_length"] == rollout_length
    assert load_hyperparams("mosaic", env_id)["rollout_batch_size"] == 50


@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("env_id", BASE_ENVS + NOVEL_ENVS)
def test_every_shipped_combination_resolves(env_id, preset):
    assert set(load_hyperparams("hip3", env_id, preset)) == set(HIP3_KEYS)
    assert load_hyperparams("sac", env_id, preset)["policy"] == "MlpPolicy"
    assert load_hyperparams("mosaic", env_id, preset)["policy"] == "MlpPolicy"


def test_presets_override_the_env_block():
    paper = load_hyperparams("hip3", "Hopper-v4")
    smoke = load_hyperparams("hip3", "Hopper-v4", "smoke")
    mini = load_hyperparams("hip3", "Hopper-v4", "mini")
    assert paper["n_timesteps"] == 100_000 and mini["n_timesteps"] == 10_000 and smoke["n_timesteps"] == 300
    assert smoke["policy_kwargs"] == {"net_arch": [32, 32]}
    assert smoke["ensemble_kwargs"] == {"n_models": 3, "n_elites": 2, "hidden_sizes": (32, 32)}
    assert smoke["n_reference_vectors"] == 2
    assert 2 <= smoke["n_online_policies"] <= smoke["n_offline_policies"] <= 4
    # A per-env value the preset does not set stays the env's.
    assert smoke["offline_rollout_length"] == paper["offline_rollout_length"] == 5
    assert load_hyperparams("hip3", "Walker2d-v4", "smoke")["offline_rollout_length"] == 1
    for preset in ("mini", "smoke"):
        for algo in ("hip3", "mosaic"):
            assert load_hyperparams(algo, "Hopper-v4", preset)["constraint_threshold"] == 0.985
    assert load_hyperparams("mosaic", "Hopper-v4")["constraint_threshold"] == -0.999
    assert load_hyperparams("sac", "Hopper-v4")["learning_starts"] == 10_000
    assert load_hyperparams("sac", "Hopper-v4", "smoke")["learning_starts"] < 300


def test_every_preset_offline_budget_is_consistent():
    for preset in PRESETS:
        params = load_hyperparams("hip3", "Hopper-v4", preset)
        produced = params["n_reference_vectors"] * 2 * params["n_local_blocks"]
        assert params["n_online_policies"] <= params["n_offline_policies"] <= produced


def test_novel_id_uses_the_base_block():
    assert base_env_id("HalfCheetahNovel-v4") == "HalfCheetah-v4"
    assert base_env_id("Hopper-v4") is None
    for base, novel in zip(BASE_ENVS, NOVEL_ENVS):
        assert load_hyperparams("hip3", novel, "mini") == load_hyperparams("hip3", base, "mini")
        assert load_hyperparams("mosaic", novel) == load_hyperparams("mosaic", base)
        # sac.yml has the novel ids itself, for rl-zoo3, which reads it without this fallback.
        assert novel in shipped("sac")


def test_string_kwargs_are_parsed():
    params = load_hyperparams("hip3", "Hopper-v4")
    assert params["policy_kwargs"] == {"net_arch": [256, 256]}
    assert params["bandit_kwargs"] == {"omega": 1.0, "learning_rate": 0.1}
    assert params["ensemble_kwargs"]["hidden_sizes"] == (200, 200, 200, 200)
    raw = load_hyperparams("hip3", "Hopper-v4", parse=False)
    assert raw["policy_kwargs"] == "dict(net_arch=[256, 256])"
    assert parse_kwargs(
        "dict(net_arch=dict(pi=[64], qf=[400, 300]), activation_fn=th.nn.Tanh, log_std_init=-3, use_expln=True, x=None)"
    ) == {
        "net_arch": {"pi": [64], "qf": [400, 300]},
        "activation_fn": nn.Tanh,
        "log_std_init": -3,
        "use_expln": True,
        "x": None,
    }
    assert parse_kwargs({"a": 1}) == {"a": 1}
    assert parse_kwargs(None) == {}
    assert parse_kwargs("{'a': (1, 2), 'b': -0.5}") == {"a": (1, 2), "b": -0.5}
    assert parse_kwargs("dict(activation_fn=nn.ReLU)")["activation_fn"] is nn.ReLU


@pytest.mark.parametrize(
    "text",
    [
        "__import__('os').system('x')",
        "dict(a=__import__('os'))",
        "dict(a=open('f'))",
        "dict(a=nn.Module)",
        "dict(a=nn.ReLU())",
        "dict(**{'a': 1})",
        "dict([('a', 1)])",
        "{**{'a': 1}}",
        "dict(a=[x for x in range(3)])",
        "dict(a=lambda: 0)",
        "dict(a=1 + 2)",
        "dict(a=-True)",
        "dict(a=os.system)",
        "dict(a=().__class__)",
        "[1, 2]",
        "{1: 2}",
        "dict(a=",
        "5",
    ],
)
def test_unsafe_or_non_dict_strings_are_rejected(text):
    with pytest.raises(ValueError):
        parse_kwargs(text, "policy_kwargs")


def test_unsafe_string_is_never_run(tmp_path):
    marker = tmp_path / "marker"
    with pytest.raises(ValueError):
        load_hyperparams(
            "hip3", "Hopper-v4", overrides={"policy_kwargs": f"__import__('pathlib').Path({str(marker)!r}).touch()"}
        )
    with pytest.raises(ValueError):  # kept as a string for rl-zoo3, but checked all the same
        load_hyperparams("sac", "Hopper-v4", overrides={"policy_kwargs": "__import__('os')"}, parse=False)
    assert not marker.exists()


def test_unknown_key_is_named(tmp_path):
    with pytest.raises(ValueError, match=r"'learning_rat'.*overrides"):
        load_hyperparams("hip3", "Hopper-v4", overrides={"learning_rat": 1e-3})
    conf = write_yaml(tmp_path / "conf.yml", {"smoke": {"n_timestep": 10}})
    with pytest.raises(ValueError, match=r"'n_timestep'.*preset smoke"):
        load_hyperparams("hip3", "Hopper-v4", "smoke", conf_file=conf)
    # Keys of another algorithm, and arguments the caller passes itself, are unknown too.
    with pytest.raises(ValueError, match="'reference_vector'"):
        load_hyperparams("sac", "Hopper-v4", overrides={"reference_vector": [0.5, 0.5]})
    with pytest.raises(ValueError, match="'seed'"):
        load_hyperparams("mosaic", "Hopper-v4", overrides={"seed": 0})


def test_unknown_env_lists_known_ones():
    with pytest.raises(ValueError, match=r"'Ant-v4'.*HalfCheetah-v4, Hopper-v4, Walker2d-v4"):
        load_hyperparams("hip3", "Ant-v4")
    with pytest.raises(ValueError, match="sb3_hip3/ModelEnv-v0"):
        load_hyperparams("mosaic", "Ant-v4")
    with pytest.raises(ValueError, match="preset"):
        load_hyperparams("hip3", "Hopper-v4", preset="huge")
    with pytest.raises(ValueError, match="algo"):
        load_hyperparams("td3", "Hopper-v4")


def test_conf_file_overrides_with_the_same_layout(tmp_path):
    conf = write_yaml(
        tmp_path / "conf.yml",
        {
            "paper": {"learning_rate": 1e-3},  # an anchor block: only what merges it sees it
            "Hopper-v4": {"gradient_steps": 7, "kappa": 2.0},
            "Ant-v4": {"n_timesteps": 1234.0, "policy": "MlpPolicy"},
            "smoke": {"kappa": 3.0},
        },
    )
    paper = load_hyperparams("hip3", "Hopper-v4", conf_file=conf, overrides={"tau": 0.01})
    assert (paper["gradient_steps"], paper["kappa"], paper["tau"], paper["learning_rate"]) == (7, 2.0, 0.01, 3e-4)
    # Order: shipped env block, shipped preset, conf env block, conf preset, overrides.
    smoke = load_hyperparams("hip3", "HopperNovel-v4", "smoke", conf_file=conf)
    assert (smoke["gradient_steps"], smoke["kappa"], smoke["n_timesteps"]) == (7, 3.0, 300)
    # An env only the conf file knows.
    ant = load_hyperparams("hip3", "Ant-v4", conf_file=conf)
    assert ant == {"n_timesteps": 1234, "policy": "MlpPolicy"}
    bad = tmp_path / "bad.yml"
    bad.write_text("- a\n- b\n")
    with pytest.raises(ValueError, match="mapping"):
        load_hyperparams("hip3", "Hopper-v4", conf_file=bad)


def test_yaml_anchor_merge_in_conf_file(tmp_path):
    conf = tmp_path / "conf.yml"
    conf.write_text("base: &base\n  kappa: 4.0\n  tau: 0.02\nWalker2d-v4:\n  <<: *base\n  tau: 0.03\n")
    params = load_hyperparams("hip3", "Walker2d-v4", conf_file=conf)
    assert (params["kappa"], params["tau"]) == (4.0, 0.03)


def test_allowed_keys_follow_the_constructors():
    mosaic_arguments = set(inspect.signature(MOSAIC.__init__).parameters) - set(hp.CALLER_ARGUMENTS)
    assert mosaic_arguments == set(hp.MOSAIC_KEYS)
    assert hp.ALLOWED_KEYS["mosaic"] - mosaic_arguments == set(hp.MODEL_ENV_KEYS + hp.ZOO_KEYS) - {"n_envs"}
    assert {"learning_starts", "train_freq", "policy_kwargs"} <= hp.ALLOWED_KEYS["sac"]
