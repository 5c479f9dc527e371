import inspect
from pathlib import Path

import gymnasium as gym
import pytest
import yaml
from torch import nn

from sb3_hip3 import hyperparameters as hp
from sb3_hip3.baselines.ls_pool import DEFAULT_PENALTIES
from sb3_hip3.baselines.mbpo import MBPO_ROLLOUT_SCHEDULES
from sb3_hip3.baselines.mopo import MOPO_UNCERTAINTY
from sb3_hip3.common.families import env_family
from sb3_hip3.hip3 import HiP3
from sb3_hip3.hyperparameters import HIP3_KEYS, PRESETS, base_env_id, load_hyperparams, parse_kwargs
from sb3_hip3.mosaic import MOSAIC

REPO_HYPERPARAMS = Path(__file__).resolve().parents[1] / "hyperparams"
#: The largest offline tau MOSAIC's critics stood on the mini Hopper model (benchmarks/results/offline_tau.md).
OFFLINE_TAU_CAP = 0.02
BASE_ENVS = ("Hopper-v4", "HalfCheetah-v4", "Walker2d-v4")
NOVEL_ENVS = ("HopperNovel-v4", "HalfCheetahNovel-v4", "Walker2dNovel-v4")
SHIPPED = ("hip3", "mosaic", "sac", "mbpo", "mopo_mbpo", "ls_pool")
BASELINES = ("mbpo", "mopo_mbpo", "ls_pool")


def shipped(algo: str) -> dict:
    with open(REPO_HYPERPARAMS / f"{algo}.yml") as file:
        return yaml.safe_load(file)


def write_yaml(path: Path, content: dict) -> Path:
    path.write_text(yaml.safe_dump(content))
    return path


def test_files_are_found_in_the_checkout():
    assert hp.default_hyperparams_dir().resolve() == REPO_HYPERPARAMS
    for algo in SHIPPED:
        assert (REPO_HYPERPARAMS / f"{algo}.yml").is_file()
    assert set(hp.ALLOWED_KEYS) == set(SHIPPED)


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
    # Every key but mosaic_kwargs (extra MOSAIC arguments), which the shipped files leave to MOSAIC's defaults.
    assert set(load_hyperparams("hip3", env_id, preset)) == set(HIP3_KEYS) - {"mosaic_kwargs"}
    assert set(load_hyperparams("ls_pool", env_id, preset)) == hp.ALLOWED_KEYS["ls_pool"] - {"mosaic_kwargs"}
    for algo in ("sac", "mosaic", "mbpo", "mopo_mbpo"):
        assert load_hyperparams(algo, env_id, preset)["policy"] == "MlpPolicy"
    for algo in ("mbpo", "mopo_mbpo"):
        params = load_hyperparams(algo, env_id, preset)
        assert params["rollout_schedule"] == list(MBPO_ROLLOUT_SCHEDULES[env_family(env_id)])
        assert {"n_timesteps", "gradient_steps", "model_train_freq", "rollout_batch_size", "eval_freq"} <= set(params)
    offline = {"offline_rollout_batch_size", "offline_updates"}
    assert offline <= set(load_hyperparams("mopo_mbpo", env_id, preset))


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


@pytest.mark.parametrize("env_id, updates_per_step", [("Hopper-v4", 20), ("HalfCheetah-v4", 40), ("Walker2d-v4", 20)])
def test_mbpo_paper_block_is_mbpos(env_id, updates_per_step):
    for algo in ("mbpo", "mopo_mbpo"):
        params = load_hyperparams(algo, env_id)
        assert params["gradient_steps"] == updates_per_step
        assert (params["model_train_freq"], params["rollout_batch_size"]) == (250, 100_000)
        assert (params["real_ratio"], params["model_retain_epochs"]) == (0.05, 1)
        assert params["ensemble_kwargs"] == {
            "n_models": 7,
            "n_elites": 5,
            "hidden_sizes": (200, 200, 200, 200),
            **({"uncertainty": MOPO_UNCERTAINTY} if algo == "mopo_mbpo" else {}),
        }
        assert params["n_timesteps"] == load_hyperparams("hip3", env_id)["n_timesteps"] == 100_000
    assert load_hyperparams("mbpo", env_id)["learning_starts"] == 5000
    # MOPO + MBPO starts online from the offline policy; MOPO's (h, lambda) come from MOPO_CONFIGS per dataset.
    mopo_mbpo = load_hyperparams("mopo_mbpo", env_id)
    assert mopo_mbpo["learning_starts"] == 0
    assert not {"penalty_coef", "offline_rollout_length"} & set(mopo_mbpo)


@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("env_id", BASE_ENVS + NOVEL_ENVS)
def test_baselines_get_hip3s_budget(env_id, preset):
    hip3 = load_hyperparams("hip3", env_id, preset)
    # ls_pool.yml is hip3.yml without the reference-vector keys, with as many penalties as reference vectors.
    ls_pool = load_hyperparams("ls_pool", env_id, preset)
    assert {key: value for key, value in ls_pool.items() if key != "penalties"} == {
        key: value for key, value in hip3.items() if key not in hp.REFERENCE_VECTOR_KEYS
    }
    assert len(ls_pool["penalties"]) == hip3["n_reference_vectors"]
    # MOPO: HiP3's offline updates n (Tg + 2 Tl) Te and parallel model rollouts.
    mopo_mbpo = load_hyperparams("mopo_mbpo", env_id, preset)
    per_vector = hip3["n_global_blocks"] + 2 * hip3["n_local_blocks"]
    assert mopo_mbpo["offline_updates"] == hip3["n_reference_vectors"] * per_vector * hip3["block_steps"]
    assert mopo_mbpo["offline_rollout_batch_size"] == hip3["offline_rollout_batch_size"]
    if preset == "paper":
        return  # MBPO's own values, see test_mbpo_paper_block_is_mbpos
    for algo in ("mbpo", "mopo_mbpo"):
        params = load_hyperparams(algo, env_id, preset)
        same = ("n_timesteps", "gradient_steps", "policy_kwargs", "ensemble_kwargs", "model_fit_kwargs", "batch_size")
        same += ("model_train_freq", "eval_freq", "n_eval_episodes")
        if algo == "mopo_mbpo":
            # The same model, whose uncertainty MOPO reads its own way (the one its lambdas were tuned for).
            assert params["ensemble_kwargs"].pop("uncertainty") == MOPO_UNCERTAINTY
        assert {key: params[key] for key in same} == {key: hip3[key] for key in same}, algo
        assert params["rollout_batch_size"] == hip3["online_rollout_batch_size"]
    # MBPO's warm-up is sac.yml's, the from-scratch baseline's.
    assert (
        load_hyperparams("mbpo", env_id, preset)["learning_starts"]
        == load_hyperparams("sac", env_id, preset)["learning_starts"]
    )


def test_ls_pool_penalties():
    assert load_hyperparams("ls_pool", "Hopper-v4")["penalties"] == list(DEFAULT_PENALTIES)
    assert load_hyperparams("ls_pool", "Hopper-v4", "smoke")["penalties"] == [0.0, 5.0]


def test_every_preset_offline_budget_is_consistent():
    for preset in PRESETS:
        params = load_hyperparams("hip3", "Hopper-v4", preset)
        produced = params["n_reference_vectors"] * 2 * params["n_local_blocks"]
        assert params["n_online_policies"] <= params["n_offline_policies"] <= produced


def test_novel_id_uses_the_base_block():
    assert base_env_id("HalfCheetahNovel-v4") == "HalfCheetah-v4"
    assert base_env_id("Hopper-v4") is None
    for base, novel in zip(BASE_ENVS, NOVEL_ENVS):
        for algo in ("hip3", *BASELINES):
            assert load_hyperparams(algo, novel, "mini") == load_hyperparams(algo, base, "mini")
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
    for algo in ("mbpo", "mopo_mbpo"):
        params = load_hyperparams(algo, "Walker2d-v4", "smoke", overrides={"replay_buffer_kwargs": "dict(real_ratio=0.1)"})
        assert params["model_fit_kwargs"] == {"max_epochs": None}
        assert params["replay_buffer_kwargs"] == {"real_ratio": 0.1}
    assert load_hyperparams("ls_pool", "Hopper-v4", "mini")["bandit_kwargs"] == {"omega": 1.0, "learning_rate": 0.1}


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
    # The baselines: MOPO's keys are not MBPO's, MBPO sets its own replay buffer, the LS pool has no reference vectors.
    for algo, key in (
        ("mbpo", "penalty_coef"),
        ("mbpo", "replay_buffer_class"),
        ("mbpo", "env_id"),
        ("mopo_mbpo", "reference_vector"),
        ("mopo_mbpo", "rollout_lenght"),
        ("ls_pool", "n_reference_vectors"),
        ("ls_pool", "constraint_threshold"),
    ):
        with pytest.raises(ValueError, match=rf"'{key}'.*{algo}"):
            load_hyperparams(algo, "Hopper-v4", "smoke", overrides={key: 1})
    conf = write_yaml(tmp_path / "baseline.yml", {"mini": {"offline_update": 10}})
    with pytest.raises(ValueError, match=r"'offline_update'.*preset mini"):
        load_hyperparams("mopo_mbpo", "Hopper-v4", "mini", conf_file=conf)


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


def test_a_preset_block_can_set_values_for_one_env(tmp_path):
    conf = write_yaml(
        tmp_path / "conf.yml",
        {
            "Hopper-v4": {"kappa": 2.0},
            "smoke": {"kappa": 3.0, "gradient_steps": 4, "Hopper-v4": {"kappa": 5.0}, "Walker2d-v4": {"tau": 0.03}},
        },
    )
    # The preset's own key, then its sub-block for the env (or the novel id's base env); other envs keep the preset's.
    for env_id in ("Hopper-v4", "HopperNovel-v4"):
        smoke = load_hyperparams("hip3", env_id, "smoke", conf_file=conf)
        assert (smoke["kappa"], smoke["gradient_steps"], smoke["tau"]) == (5.0, 4, 0.005)
    assert load_hyperparams("hip3", "Hopper-v4", conf_file=conf)["kappa"] == 2.0
    walker = load_hyperparams("hip3", "Walker2d-v4", "smoke", conf_file=conf)
    assert (walker["kappa"], walker["tau"]) == (3.0, 0.03)
    # A sub-block's keys are checked, and named by where they are.
    write_yaml(conf, {"smoke": {"Hopper-v4": {"kapa": 1.0}}})
    with pytest.raises(ValueError, match=r"'kapa'.*preset smoke: Hopper-v4"):
        load_hyperparams("hip3", "Hopper-v4", "smoke", conf_file=conf)
    write_yaml(conf, {"smoke": {"Hopper-v4": 1.0}})
    with pytest.raises(ValueError, match="preset smoke: Hopper-v4 must be a mapping"):
        load_hyperparams("hip3", "Walker2d-v4", "smoke", conf_file=conf)


@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("algo", ("hip3", "ls_pool"))
def test_every_presets_top_k_selection_fits_its_budget_on_halfcheetah(algo, preset):
    # HalfCheetah never ends an episode early, so the selection takes its full count of real steps: the cut rollouts
    # of every pool policy, then whole episodes of the finalists.
    for env_id in ("HalfCheetah-v4", "HalfCheetahNovel-v4"):
        params = load_hyperparams(algo, env_id, preset)
        steps = params["n_offline_policies"] * params["topk_rollouts"] * params["topk_horizon"]
        if params["topk_finalists"]:
            finalists = max(params["topk_finalists"], params["n_online_policies"])
            steps += finalists * params["topk_finalist_episodes"] * gym.spec("HalfCheetah-v4").max_episode_steps
        assert steps < params["n_timesteps"], (env_id, steps)


def test_yaml_anchor_merge_in_conf_file(tmp_path):
    conf = tmp_path / "conf.yml"
    conf.write_text("base: &base\n  kappa: 4.0\n  tau: 0.02\nWalker2d-v4:\n  <<: *base\n  tau: 0.03\n")
    params = load_hyperparams("hip3", "Walker2d-v4", conf_file=conf)
    assert (params["kappa"], params["tau"]) == (4.0, 0.03)


def test_allowed_keys_are_the_constructors_arguments_a_file_may_set(tmp_path):
    # Read from the signatures: a constructor argument is a file key unless the caller sets it.
    hip3_arguments = set(inspect.signature(HiP3.__init__).parameters)
    caller = {"self", "env_id", "run_dir", "n_jobs", "executor", "log_formats", "seed", "device", "verbose"}
    assert hp.ALLOWED_KEYS["hip3"] == hip3_arguments - caller | {"n_timesteps", "policy"}
    assert hp.ALLOWED_KEYS["mosaic"] >= set(inspect.signature(MOSAIC.__init__).parameters) - set(hp.CALLER_ARGUMENTS)
    assert {"learning_starts", "train_freq", "policy_kwargs"} <= hp.ALLOWED_KEYS["sac"]
    # MBPO fixes its replay buffer class and takes its model's settings; MOPO + MBPO adds the offline stage's.
    assert (
        "replay_buffer_class" not in hp.ALLOWED_KEYS["mbpo"] and {"model_train_freq", "real_ratio"} <= hp.ALLOWED_KEYS["mbpo"]
    )
    assert hp.ALLOWED_KEYS["mopo_mbpo"] == hp.ALLOWED_KEYS["mbpo"] | set(hp.MOPO_OFFLINE_KEYS)
    # The LS pool: HiP3's arguments but the reference vectors', and its penalties.
    assert hp.ALLOWED_KEYS["ls_pool"] == hp.ALLOWED_KEYS["hip3"] - set(hp.REFERENCE_VECTOR_KEYS) | {"penalties"}
    # What the caller sets is refused in a file, by name.
    conf = tmp_path / "conf.yml"
    conf.write_text("Hopper-v4:\n  seed: 3\n")
    with pytest.raises(ValueError, match="seed"):
        load_hyperparams("hip3", "Hopper-v4", conf_file=conf)


@pytest.mark.parametrize("preset", [p for p in PRESETS if p != "paper"])
@pytest.mark.parametrize("env_id", BASE_ENVS)
def test_scaled_presets_scale_the_offline_target_update_with_the_budget(env_id, preset):
    # Table 6 gives each reference vector (Tg + 2 Tl) Te updates at tau = 0.005; a preset with f times fewer updates per
    # vector must move its target networks f times faster, up to the measured stability cap of 0.02, and MOPO on
    # HiP3's budget the same.
    def per_vector(params):
        return (params["n_global_blocks"] + 2 * params["n_local_blocks"]) * params["block_steps"]

    paper, scaled = load_hyperparams("hip3", env_id), load_hyperparams("hip3", env_id, preset)
    expected = min(OFFLINE_TAU_CAP, paper["offline_tau"] * per_vector(paper) / per_vector(scaled))
    assert scaled["offline_tau"] == pytest.approx(expected)
    ls_pool = load_hyperparams("ls_pool", env_id, preset)
    assert ls_pool["offline_tau"] == pytest.approx(expected) and per_vector(ls_pool) == per_vector(scaled)
    mopo = load_hyperparams("mopo_mbpo", env_id, preset)
    mopo_paper = load_hyperparams("mopo_mbpo", env_id)
    n = scaled["n_reference_vectors"]
    assert mopo["offline_updates"] == n * per_vector(scaled)
    mopo_factor = mopo_paper["offline_updates"] / mopo["offline_updates"]
    assert mopo["offline_tau"] == pytest.approx(min(OFFLINE_TAU_CAP, mopo_paper["offline_tau"] * mopo_factor))
    mosaic = load_hyperparams("mosaic", env_id, preset)
    assert mosaic["tau"] == pytest.approx(expected)
    # No preset caps the model fit: every ensemble trains until early stopping.
    for algo in ("hip3", "ls_pool", "mbpo", "mopo_mbpo"):
        assert load_hyperparams(algo, env_id, preset)["model_fit_kwargs"].get("max_epochs") is None, algo


def test_midi_budget():
    midi = load_hyperparams("hip3", "Hopper-v4", "midi")
    offline = midi["n_reference_vectors"] * (midi["n_global_blocks"] + 2 * midi["n_local_blocks"]) * midi["block_steps"]
    assert offline >= 200_000 and midi["n_timesteps"] >= 30_000
    for algo in ("sac", "mbpo", "mopo_mbpo", "ls_pool"):
        params = load_hyperparams(algo, "Hopper-v4", "midi")
        assert params["n_timesteps"] == midi["n_timesteps"] and params["gradient_steps"] == midi["gradient_steps"], algo
