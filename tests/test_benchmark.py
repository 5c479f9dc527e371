import dataclasses
import glob
import json
import os
import shutil
import subprocess
import sys

import pandas as pd
import pytest
import torch as th

from sb3_hip3.benchmark import (
    ABLATIONS,
    METHOD_REVISIONS,
    ONLINE_REVISIONS,
    RUN_COLUMNS,
    Job,
    Layout,
    check_ablation,
    collect_pools,
    collect_runs,
    default_variant,
    execute,
    finished_ensemble_twin,
    finished_twin,
    has_current_result,
    hip3_standing,
    is_done,
    jobs_to_run,
    main,
    method_settings,
    offline_updates,
    plan,
    pool_digest,
    pool_summary,
    prerequisites,
    preset_settings,
    run_benchmark,
    settings_hash,
    summary_table,
    write_report,
)
from sb3_hip3.common.pareto import non_dominated_mask
from sb3_hip3.hip3 import HiP3

CELL = [("Hopper-v4", "random")]


def done_stamps(root):
    return {path: os.stat(path).st_mtime_ns for path in glob.glob(os.path.join(root, "jobs", "*", "done.json"))}


@pytest.mark.slow
def test_smoke_benchmark_shares_artifacts_and_resumes(tmp_path):
    out = str(tmp_path)
    methods = ("hip3", "sac", "mopo_mbpo")
    runs = run_benchmark("smoke", out, cells=CELL, seeds=(0,), methods=methods, jobs=2, progress_bar=False)
    root = os.path.join(out, "smoke")

    assert set(RUN_COLUMNS) <= set(pd.read_csv(os.path.join(root, "runs.csv")).columns)
    final = runs.sort_values("online_steps").groupby(["method", "task"]).tail(1)
    assert sorted(map(tuple, final[["method", "task"]].to_numpy())) == [
        (m, t) for m in sorted(methods) for t in ("novel", "same")
    ]
    # Every method had the same online budget, HiP3's top-K rollouts included.
    assert (final["online_steps"] == 300).all()
    # Offline artifacts exist once per (dataset, seed) and serve both tasks: one ensemble, one HiP3 pool, one MOPO.
    artifacts = os.path.join(root, "artifacts", "hopper-random", "seed0")
    assert glob.glob(os.path.join(root, "artifacts", "*", "*", "ensemble.pt")) == [os.path.join(artifacts, "ensemble.pt")]
    assert len(glob.glob(os.path.join(artifacts, "hip3-*", "pool.zip"))) == 1
    assert len(glob.glob(os.path.join(artifacts, "mopo_mbpo-*", "mopo.zip"))) == 1
    assert len(glob.glob(os.path.join(root, "jobs", "offline-*"))) == 2
    report = open(os.path.join(root, "REPORT.md")).read()
    assert "| Hopper-v4 | random | same |" in report and "**" in report and "online env steps" in report
    # Each HiP3 run names the pool it ran on; SAC reads none.
    jobs = os.path.join(root, "jobs")
    hip3_run = json.load(open(os.path.join(jobs, "online-hip3-hopper-random-same-seed0", "done.json")))
    online = Job("online", "hip3", "Hopper-v4", "random", 0, "same")
    assert hip3_run["pool_digest"] == pool_digest(online, Layout(root, None, "smoke")) is not None
    assert "pool_digest" not in json.load(open(os.path.join(jobs, "online-sac-hopper-random-same-seed0", "done.json")))
    assert "## Where hip3 wins and where it loses" in report and "hip3 has the best mean in" in report
    assert sorted(os.listdir(os.path.join(root, "curves"))) == ["hopper-random-novel.png", "hopper-random-same.png"]
    # pools.csv: one row per policy of the one HiP3 pool, its front marked as the non-dominated (J_r, J_u).
    pools = pd.read_csv(os.path.join(root, "pools.csv"))
    assert len(pools) == 4 and set(pools["method"]) == {"hip3"} and (pools["real_return"] > 0).all()
    front = pools[["J_r", "J_u"]].to_numpy()
    assert list(pools["on_front"]) == non_dominated_mask(front).tolist()
    assert pools["q_r_s0"].notna().all() and (pools["discounted_return"] <= pools["real_return"] + 1e-9).all()
    # switch.csv: the fine-tuned methods at the switch and 100 and 250 steps after it; SAC starts from scratch.
    switch = pd.read_csv(os.path.join(root, "switch.csv"))
    assert set(switch["method"]) == {"hip3", "mopo_mbpo"}
    for _, group in switch.groupby(["method", "task"]):
        assert {0, 100, 250} <= set(group["online_steps"])
    assert "## The pools at the switch" in report and "## The first online steps" in report

    # A second run finds everything done and reruns nothing.
    stamps = done_stamps(root)
    again = run_benchmark("smoke", out, cells=CELL, seeds=(0,), methods=methods, jobs=2, progress_bar=False)
    assert done_stamps(root) == stamps
    pd.testing.assert_frame_equal(again.reset_index(drop=True), runs.reset_index(drop=True))

    # An unfinished job is the only one that runs again.
    unfinished = os.path.join(root, "jobs", "online-sac-hopper-random-novel-seed0", "done.json")
    os.remove(unfinished)
    run_benchmark("smoke", out, cells=CELL, seeds=(0,), methods=methods, jobs=2, progress_bar=False)
    after = done_stamps(root)
    assert {path for path in after if after[path] != stamps.get(path)} == {unfinished}

    # A fresh clone (results without their artifacts) rebuilds nothing while every online job is done...
    shutil.rmtree(os.path.join(root, "artifacts"))
    stamps = done_stamps(root)
    run_benchmark("smoke", out, cells=CELL, seeds=(0,), methods=methods, jobs=2, progress_bar=False)
    assert done_stamps(root) == stamps and not os.path.exists(os.path.join(root, "artifacts"))
    # ... and only what an unfinished job reads: HiP3's ensemble and pool, not MOPO's policy.
    unfinished = os.path.join(root, "jobs", "online-hip3-hopper-random-same-seed0", "done.json")
    os.remove(unfinished)
    run_benchmark("smoke", out, cells=CELL, seeds=(0,), methods=methods, jobs=2, progress_bar=False)
    after = done_stamps(root)
    rebuilt = {"ensemble-hopper-random-seed0", "offline-hip3-hopper-random-seed0", "online-hip3-hopper-random-same-seed0"}
    assert {path for path in after if after[path] != stamps.get(path)} == {
        os.path.join(root, "jobs", name, "done.json") for name in rebuilt
    }
    assert not glob.glob(os.path.join(artifacts, "mopo_mbpo-*"))


def test_ablation_variants_share_the_offline_pool(tmp_path):
    layout = Layout(str(tmp_path), None, "smoke")
    stages = plan("smoke", CELL, ("same",), (0,), ("hip3",), "bandit", layout)
    offline = [job for job in stages[-2] if job.kind == "offline"]
    online = stages[-1]
    # Five bandits, one pool: the bandit only changes the online stage.
    assert len(online) == 5 and len(offline) == 1
    refvec = plan("smoke", CELL, ("same",), (0,), ("hip3",), "refvec", layout)
    assert len([job for job in refvec[-2] if job.kind == "offline"]) == 3
    assert Job("online", "hip3", "Hopper-v4", "random", 0, "same").name == "online-hip3-hopper-random-same-seed0"


def test_an_ablation_can_run_some_of_its_variants(tmp_path):
    layout = Layout(str(tmp_path), None, "smoke")
    stages = plan("smoke", CELL, ("same", "novel"), (0,), ("hip3",), "k", layout, ["K=3", "K=1"])
    # The ablation's order, whatever the order asked.
    assert [job.variant for job in stages[-1]] == ["K=1", "K=1", "K=3", "K=3"]
    with pytest.raises(ValueError, match=r"no variant \['K=2'\]"):
        run_benchmark("smoke", str(tmp_path), cells=CELL, ablation="k", variants=["K=2"], progress_bar=False)
    with pytest.raises(ValueError, match="give the ablation"):
        run_benchmark("smoke", str(tmp_path), cells=CELL, variants=["K=1"], progress_bar=False)
    assert not os.listdir(tmp_path)
    # smoke's 4-policy pool refuses K = 5 and 10 (test_bad_arguments), not the variants left out.
    check_ablation("k", CELL, "smoke", ["K=1", "K=3"])


@pytest.mark.parametrize("ablation", sorted(ABLATIONS))
def test_every_ablation_variant_is_a_valid_hip3(ablation, tmp_path):
    # The shared start takes 28 global blocks of each vector: midi's (mini's vectors have 18).
    preset = "midi" if ablation == "start" else "mini"
    for name, overrides in ABLATIONS[ablation].items():
        settings = preset_settings("Hopper-v4", preset, tuple(sorted(overrides.items())))
        settings.pop("n_timesteps")
        hip3 = HiP3("Hopper-v4", run_dir=str(tmp_path), **settings)
        for key in overrides:
            assert getattr(hip3, {"bandit": "bandit_name"}.get(key, key)) == settings[key], (name, key)
    if ablation == "bandit":
        # LinUCB keeps the preset's omega; the others run with their own defaults.
        variants = ABLATIONS["bandit"].items()
        resolved = {name: preset_settings("Hopper-v4", "mini", tuple(sorted(o.items()))) for name, o in variants}
        assert resolved["bandit=linucb"]["bandit_kwargs"]["omega"] == 1.0
        assert resolved["bandit=ucb"]["bandit_kwargs"] == {}


def test_a_shared_start_takes_its_blocks_from_the_vectors_and_keeps_the_budget():
    grid = preset_settings("Hopper-v4", "midi")
    shared = preset_settings("Hopper-v4", "midi", (("shared_start_blocks", 140),))
    assert offline_updates(shared) == offline_updates(grid) == 200_000
    assert (shared["n_global_blocks"], grid["n_global_blocks"]) == (36 - 28, 36)
    lineage = shared["shared_start_blocks"] + shared["n_global_blocks"] + 2 * shared["n_local_blocks"]
    assert lineage * shared["block_steps"] == 152_000
    with pytest.raises(ValueError, match="would take 28 of each reference vector's 18 global blocks in preset 'mini'"):
        preset_settings("Hopper-v4", "mini", (("shared_start_blocks", 140),))


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="Unknown methods"):
        run_benchmark("smoke", "unused", methods=("dreamer",))
    # smoke keeps 4 offline policies: K = 5 and 10 are refused before any job runs.
    with pytest.raises(ValueError, match=r"K=5 on Hopper-v4: n_online_policies \(5\) exceeds n_offline_policies \(4\)"):
        run_benchmark("smoke", str(tmp_path), cells=CELL, ablation="k", progress_bar=False)
    assert not os.path.exists(tmp_path / "smoke-ablation-k")
    # mini's one online policy leaves a bandit ablation nothing to compare.
    with pytest.raises(ValueError, match="bandit=ucb on Hopper-v4: one online policy leaves the bandit nothing to choose"):
        check_ablation("bandit", CELL, "mini")
    check_ablation("bandit", CELL, "smoke")
    with pytest.raises(SystemExit):
        main(["--only", "ant-random"])


@pytest.mark.slow
def test_a_failed_job_stops_only_the_jobs_that_read_it(tmp_path):
    # A dataset that cannot be read fails its ensemble; HiP3 reads that ensemble, SAC reads nothing and still runs.
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    (data_dir / "hopper-random.npz").write_bytes(b"not an npz archive")
    with pytest.raises(RuntimeError) as error:
        run_benchmark(
            "smoke", str(tmp_path / "out"), data_dir=str(data_dir), cells=CELL, tasks=("same",), seeds=(0,),
            methods=("hip3", "sac"), jobs=1, progress_bar=False,
        )  # fmt: skip
    message = str(error.value)
    assert "ensemble-hopper-random-seed0" in message.splitlines()[1]
    assert message.splitlines()[-1] == (
        "Not run, as they read what a failed job makes: offline-hip3-hopper-random-seed0, online-hip3-hopper-random-same-seed0"
    )
    runs = pd.read_csv(tmp_path / "out" / "smoke" / "runs.csv")
    assert set(runs["method"]) == {"sac"} and runs["online_steps"].max() == 300


def test_a_missing_artifact_makes_its_job_run_again(tmp_path):
    layout = Layout(str(tmp_path), None, "smoke")
    job = Job("ensemble", "", "Hopper-v4", "random", 0)
    os.makedirs(layout.job_dir(job))
    with open(os.path.join(layout.job_dir(job), "done.json"), "w") as file:
        json.dump({"settings_hash": settings_hash(job, "smoke")}, file)
    assert not is_done(job, layout)
    os.makedirs(os.path.dirname(layout.ensemble_path("Hopper-v4", "random", 0)))
    open(layout.ensemble_path("Hopper-v4", "random", 0), "w").write("model")
    assert is_done(job, layout)


def test_an_ensemble_fitted_elsewhere_to_the_same_data_is_copied_not_refitted(tmp_path, hopper_data, monkeypatch):
    from conftest import as_offline_dataset

    from sb3_hip3.benchmark import runners

    data_dir = tmp_path / "data"
    dataset = as_offline_dataset({key: value[:600] for key, value in hopper_data.items()})
    dataset.save(data_dir / "hopper-random.npz")
    job = Job("ensemble", "", "Hopper-v4", "random", 0)
    grid = Layout(str(tmp_path / "smoke"), str(data_dir), "smoke", results_root=str(tmp_path))
    execute(job, grid, "smoke")
    with open(os.path.join(grid.job_dir(job), "done.json")) as file:
        fitted = json.load(file)
    (record,) = fitted["records"]
    assert record["dataset_sha256"] == dataset.content_hash()
    # Where it was computed: a rebuild on other CPU kernels need not repeat it to the bit.
    assert fitted["machine"] == runners.machine_record() and fitted["machine"]["torch"] == th.__version__
    assert 0 < record["holdout_mse"] < float("inf") and record["fitted_in"] == "smoke"

    # An ablation of the same preset and data takes the grid's model: no second fit.
    def no_fit(*args, **kwargs):
        raise AssertionError("the ensemble was fitted again")

    monkeypatch.setattr(runners, "fit_ensemble", no_fit)
    ablation = Layout(str(tmp_path / "smoke-ablation-k"), str(data_dir), "smoke", results_root=str(tmp_path))
    twin = finished_ensemble_twin(job, ablation, record["dataset_sha256"])
    assert twin == (grid.ensemble_path("Hopper-v4", "random", 0), fitted["records"])
    execute(job, ablation, "smoke")
    with open(os.path.join(ablation.job_dir(job), "done.json")) as file:
        assert json.load(file)["records"] == fitted["records"]
    with (
        open(grid.ensemble_path("Hopper-v4", "random", 0), "rb") as a,
        open(ablation.ensemble_path("Hopper-v4", "random", 0), "rb") as b,
    ):
        assert a.read() == b.read()
    assert is_done(job, ablation)

    # Other data (or another seed's settings) is no twin: that job fits its own model.
    assert finished_ensemble_twin(job, ablation, "0" * 64) is None
    assert finished_ensemble_twin(dataclasses.replace(job, seed=1), ablation, record["dataset_sha256"]) is None
    other_data = Layout(str(tmp_path / "smoke-ablation-bandit"), str(tmp_path / "none"), "smoke", results_root=str(tmp_path))
    as_offline_dataset({key: value[600:1200] for key, value in hopper_data.items()}).save(
        other_data.dataset_path("Hopper-v4", "random")
    )
    with pytest.raises(AssertionError, match="fitted again"):
        execute(job, other_data, "smoke")


def _write_done(layout, job, **content):
    os.makedirs(layout.job_dir(job), exist_ok=True)
    done = {"job": dataclasses.asdict(job), "settings_hash": settings_hash(job, layout.preset), **content}
    with open(os.path.join(layout.job_dir(job), "done.json"), "w") as file:
        json.dump(done, file)


def test_a_fresh_clone_rebuilds_only_the_artifacts_a_job_to_run_reads(tmp_path):
    layout = Layout(str(tmp_path / "smoke"), None, "smoke", results_root=str(tmp_path))
    # A clone: the dataset is there, the ensemble's and the pool's results are current but their artifacts are gone.
    os.makedirs(os.path.dirname(layout.dataset_path("Hopper-v4", "random")))
    open(layout.dataset_path("Hopper-v4", "random"), "w").write("data")
    ensemble, offline = Job("ensemble", "", "Hopper-v4", "random", 0), Job("offline", "hip3", "Hopper-v4", "random", 0)
    for job in (Job("dataset", "", "Hopper-v4", "random", 0), ensemble, offline):
        _write_done(layout, job)
    # The same-task run is finished in an ablation, by a variant of the grid's settings.
    twin = Job("online", "hip3", "Hopper-v4", "random", 0, "same", "finalists=0", (("topk_finalists", 0),))
    _write_done(Layout(str(tmp_path / "smoke-ablation-finalists"), None, "smoke"), twin, records=[])
    same = Job("online", "hip3", "Hopper-v4", "random", 0, "same")
    assert finished_twin(same, layout) is not None

    stages = plan("smoke", CELL, ("same",), (0,), ("hip3",), None, layout)
    needs = prerequisites(stages)
    assert needs[same] == {ensemble, offline}
    # Copying the twin reads nothing: no model fit, no pool.
    assert jobs_to_run(stages, needs, layout) == [same] and needs[same] == set()

    stages = plan("smoke", CELL, ("same", "novel"), (0,), ("hip3",), None, layout)
    novel = dataclasses.replace(same, task="novel")
    # The novel task has no twin: its ensemble and pool are rebuilt (the dataset is there).
    assert jobs_to_run(stages, prerequisites(stages), layout) == [ensemble, offline, same, novel]


def test_a_job_of_other_settings_runs_again_and_leaves_the_report(tmp_path):
    layout = Layout(str(tmp_path), None, "smoke")
    job = Job("online", "sac", "Hopper-v4", "random", 0, "same")
    record = {"online_steps": 300, "normalized_score": 1.0, "return": 20.0}
    os.makedirs(layout.job_dir(job))
    done = {"job": dataclasses.asdict(job), "settings_hash": settings_hash(job, "smoke"), "wall_s": 1.0, "records": [record]}
    with open(os.path.join(layout.job_dir(job), "done.json"), "w") as file:
        json.dump(done, file)
    assert is_done(job, layout) and len(collect_runs(layout)) == 1
    # The same job under other settings (here: another preset's hyper-parameters) is not the finished one.
    assert settings_hash(job, "mini") != settings_hash(job, "smoke")
    other = Layout(str(tmp_path), None, "mini")
    assert not is_done(job, other) and collect_runs(other).empty
    # The offline artifacts follow the offline settings: a bandit change shares the pool, a block change does not.
    offline = Job("offline", "hip3", "Hopper-v4", "random", 0)
    bandit = Job("online", "hip3", "Hopper-v4", "random", 0, "same", overrides=(("bandit", "ucb"),))
    blocks = Job("online", "hip3", "Hopper-v4", "random", 0, "same", overrides=(("block_steps", 30),))
    assert layout.offline_dir(bandit) == layout.offline_dir(offline) != layout.offline_dir(blocks)


def test_a_method_hash_follows_only_the_keys_it_reads(monkeypatch):
    from sb3_hip3.benchmark import settings as benchmark

    jobs = {method: Job("online", method, "Hopper-v4", "random", 0, "same") for method in ("hip3", "sac", "mbpo", "mopo_mbpo")}
    before = {method: settings_hash(job, "smoke") for method, job in jobs.items()}
    original = benchmark.preset_settings

    def edited(key, value):
        monkeypatch.setattr(benchmark, "preset_settings", lambda *args, **kwargs: {**original(*args, **kwargs), key: value})
        return {method: settings_hash(job, "smoke") != before[method] for method, job in jobs.items()}

    # A HiP3-only key (the bandit's) reruns HiP3 alone; a Dyna key the model-based methods; a SAC key all of them.
    assert edited("bandit_kwargs", {"omega": 2.0}) == {"hip3": True, "sac": False, "mbpo": False, "mopo_mbpo": False}
    assert edited("real_ratio", 0.5) == {"hip3": True, "sac": False, "mbpo": True, "mopo_mbpo": True}
    assert edited("learning_rate", 1e-3) == {"hip3": True, "sac": True, "mbpo": True, "mopo_mbpo": True}
    # An opt-in option at its neutral value is not in the hash (results made before it existed stay); any other value is.
    assert edited("anchor_coef", 0.0)["hip3"] is False and edited("anchor_coef", 0.5)["hip3"] is True
    assert edited("online_objective", "tradeoff")["hip3"] is True
    monkeypatch.setattr(benchmark, "preset_settings", original)
    # A method's code revision is part of its hash only.
    monkeypatch.setitem(benchmark.METHOD_REVISIONS, "sac", benchmark.METHOD_REVISIONS["sac"] + 1)
    assert settings_hash(jobs["sac"], "smoke") != before["sac"] and settings_hash(jobs["hip3"], "smoke") == before["hip3"]
    # An online revision reruns that method's online jobs and keeps its pools.
    offline_hip3 = Job("offline", "hip3", "Hopper-v4", "random", 0)
    pool_hash = settings_hash(offline_hip3, "smoke")
    monkeypatch.setitem(benchmark.ONLINE_REVISIONS, "hip3", benchmark.ONLINE_REVISIONS["hip3"] + 1)
    assert settings_hash(jobs["hip3"], "smoke") != before["hip3"] and settings_hash(offline_hip3, "smoke") == pool_hash
    # A setting's revision reruns the jobs that set it away from neutral, and no other.
    kept = Job("online", "hip3", "Hopper-v4", "random", 0, "same", "kept", (("keep_pool_policies", True),))
    kept_hash, default_hash = settings_hash(kept, "smoke"), settings_hash(jobs["hip3"], "smoke")
    revision = benchmark.SETTING_REVISIONS["keep_pool_policies"]
    monkeypatch.setitem(benchmark.SETTING_REVISIONS, "keep_pool_policies", revision + 1)
    assert settings_hash(kept, "smoke") != kept_hash and settings_hash(jobs["hip3"], "smoke") == default_hash
    # The offline MOPO job reads no online key; a job reading a key outside its method's fails loudly.
    offline = method_settings(Job("offline", "mopo_mbpo", "Hopper-v4", "random", 0), "smoke")
    assert "n_reference_vectors" in offline and "gradient_steps" not in offline and "n_timesteps" not in offline
    with pytest.raises(KeyError):
        method_settings(jobs["sac"], "smoke")["bandit_kwargs"]


def test_each_job_waits_for_what_it_reads_not_for_a_whole_stage(tmp_path):
    layout = Layout(str(tmp_path), None, "smoke")
    cells = [("Hopper-v4", "random"), ("Hopper-v4", "medium-replay")]
    stages = plan("smoke", cells, ("same",), (0, 1), ("sac", "hip3", "mopo_mbpo", "d3rlpy_iql"), None, layout)
    needs = {job.name: {other.name for other in wanted} for job, wanted in prerequisites(stages).items()}
    random, replay = "dataset-hopper-random-seed0", "dataset-hopper-medium-replay-seed0"
    # An ensemble waits for its dataset alone, a pool for its dataset and its seed's model.
    assert needs["ensemble-hopper-random-seed1"] == {random}
    assert needs["offline-hip3-hopper-random-seed0"] == {random, "ensemble-hopper-random-seed0"}
    # An online job waits for its own method's pool and its seed's model, not for the other seed or the other method.
    assert needs["online-hip3-hopper-random-same-seed0"] == {
        random, "ensemble-hopper-random-seed0", "offline-hip3-hopper-random-seed0",
    }  # fmt: skip
    assert needs["online-mopo_mbpo-hopper-medium-replay-same-seed1"] == {
        replay, "ensemble-hopper-medium-replay-seed1", "offline-mopo_mbpo-hopper-medium-replay-seed1",
    }  # fmt: skip
    # A peer reads the dataset alone; SAC nothing, and its copy on the other dataset its twin.
    assert needs["online-d3rlpy_iql-hopper-random-same-seed0"] == {random}
    assert needs["online-sac-hopper-random-same-seed1"] == set()
    assert needs["online-sac-hopper-medium-replay-same-seed1"] == {"online-sac-hopper-random-same-seed1"}
    # Every prerequisite comes from an earlier stage, so the loop cannot wait on itself.
    stage_of = {job.name: index for index, stage in enumerate(stages) for job in stage}
    assert all(stage_of[other] < stage_of[name] for name, wanted in needs.items() for other in wanted)


def test_a_method_that_reads_no_dataset_runs_once_per_env(tmp_path):
    layout = Layout(str(tmp_path), None, "smoke")
    cells = [("Hopper-v4", "random"), ("Hopper-v4", "medium-replay")]
    stages = plan("smoke", cells, ("same",), (0,), ("sac", "hip3"), None, layout)
    # SAC's medium-replay job is its random one: it waits in the last stage, while HiP3 runs in both cells.
    assert [job.name for job in stages[-1]] == ["online-sac-hopper-medium-replay-same-seed0"]
    assert {job.name for job in stages[-2]} == {
        "online-sac-hopper-random-same-seed0", "online-hip3-hopper-random-same-seed0",
        "online-hip3-hopper-medium-replay-same-seed0",
    }  # fmt: skip
    twin, copy = stages[-2][0], stages[-1][0]
    record = {"online_steps": 300, "normalized_score": 3.0, "return": 60.0}
    os.makedirs(layout.job_dir(twin))
    with open(os.path.join(layout.job_dir(twin), "done.json"), "w") as file:
        json.dump(
            {
                "job": dataclasses.asdict(twin),
                "settings_hash": settings_hash(twin, "smoke"),
                "wall_s": 9.0,
                "machine": {"cpu": "the twin's", "cpu_capability": "AVX2"},
                "records": [record],
            },
            file,
        )
    # Copied, not run (a real SAC job would take far longer and write its own records).
    assert execute(copy, layout, "smoke") == copy.name and is_done(copy, layout)
    done = json.load(open(os.path.join(layout.job_dir(copy), "done.json")))
    assert done["records"] == [record] and done["same_as"] == twin.name and done["job"]["dataset"] == "medium-replay"
    # The copy computed nothing: its time and its machine stay the twin's.
    assert done["wall_s"] == 0.0 and done["machine"] == {"cpu": "the twin's", "cpu_capability": "AVX2"}
    assert sorted(collect_runs(layout)["dataset"]) == ["medium-replay", "random"]


def test_a_job_another_process_runs_fails_at_once_and_writes_nothing(tmp_path):
    # A restarted runner beside a worker its stopped predecessor left running: the two must not share a job.
    layout = Layout(str(tmp_path), None, "smoke")
    twin = Job("online", "sac", "Hopper-v4", "random", 0, "same")
    copy = dataclasses.replace(twin, dataset="medium-replay")
    _write_result(layout, twin, settings_hash(twin, "smoke"), {"online_steps": 300, "normalized_score": 3.0})
    log = os.path.join(layout.job_dir(copy), "log.txt")
    os.makedirs(layout.job_dir(copy))
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_SCRIPT, log], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(RuntimeError, match=f"job {copy.name} is running in another process"):
            execute(copy, layout, "smoke")
        assert not os.path.exists(os.path.join(layout.job_dir(copy), "done.json")) and os.path.getsize(log) == 0
    finally:
        holder.communicate("")
    # Once the other process is gone, the job runs (here: copies its twin).
    assert execute(copy, layout, "smoke") == copy.name and is_done(copy, layout)


#: A process that holds a job's log as a running job does, until its stdin closes.
HOLD_SCRIPT = """
import sys
from sb3_hip3.common.io import hold_exclusively
with open(sys.argv[1], "a") as log:
    hold_exclusively(log, "the first run")
    print("held", flush=True)
    sys.stdin.read()
"""


def _write_result(layout, job, settings, record):
    os.makedirs(layout.job_dir(job), exist_ok=True)
    result = {"job": dataclasses.asdict(job), "settings_hash": settings, "wall_s": 9.0, "records": [record]}
    with open(os.path.join(layout.job_dir(job), "done.json"), "w") as file:
        json.dump(result, file)


def test_a_variant_with_the_presets_settings_takes_the_grids_result(tmp_path):
    grid = Layout(str(tmp_path / "smoke"), None, "smoke", results_root=str(tmp_path))
    layout = Layout(str(tmp_path / "smoke-ablation-ascent"), None, "smoke", results_root=str(tmp_path))
    mgda, unit = plan("smoke", CELL, ("same",), (0,), ("hip3",), "ascent", layout)[-1]
    assert (mgda.variant, unit.variant) == ("ascent=mgda", "ascent=unit")
    grid_job = dataclasses.replace(mgda, variant="", overrides=())
    record = {"online_steps": 300, "normalized_score": 4.0, "return": 80.0}
    # A grid result of other settings (an edited YAML) is not the variant's.
    _write_result(grid, grid_job, "0" * 40, record)
    assert finished_twin(mgda, layout) is None
    _write_result(grid, grid_job, settings_hash(grid_job, "smoke"), record)
    assert finished_twin(unit, layout) is None
    assert execute(mgda, layout, "smoke") == mgda.name and is_done(mgda, layout)
    done = json.load(open(os.path.join(layout.job_dir(mgda), "done.json")))
    assert done["records"] == [record] and done["wall_s"] == 0.0
    assert done["same_as"] == os.path.join("smoke", "jobs", grid_job.name) and done["job"]["variant"] == "ascent=mgda"


def test_the_grid_takes_a_finished_variant_of_its_own_settings(tmp_path):
    grid = Layout(str(tmp_path / "smoke"), None, "smoke", results_root=str(tmp_path))
    bandits = Layout(str(tmp_path / "smoke-ablation-bandit"), None, "smoke", results_root=str(tmp_path))
    grid_job = plan("smoke", CELL, ("same",), (0,), ("hip3",), None, grid)[-1][0]
    linucb, ucb = (Job(**{**dataclasses.asdict(grid_job), "variant": name, "overrides": tuple(sorted(o.items()))})
                   for name, o in list(ABLATIONS["bandit"].items())[:2])  # fmt: skip
    assert (linucb.variant, ucb.variant) == ("bandit=linucb", "bandit=best")
    record = {"online_steps": 300, "normalized_score": 5.0, "return": 90.0}
    _write_result(bandits, ucb, settings_hash(ucb, "smoke"), record)
    # Another bandit is another run; the preset's own bandit is the grid's run.
    assert finished_twin(grid_job, grid) is None
    _write_result(bandits, linucb, settings_hash(linucb, "smoke"), record)
    assert finished_twin(grid_job, grid) == (linucb, bandits.job_dir(linucb))
    # Without results_root a layout looks nowhere else.
    assert finished_twin(grid_job, Layout(grid.root, None, "smoke")) is None


def test_report_only_rewrites_the_report_from_finished_jobs_and_keeps_its_command(tmp_path, capsys):
    layout = Layout(str(tmp_path / "smoke"), None, "smoke")
    for seed, score in ((0, 4.0), (1, 6.0)):
        job = Job("online", "sac", "Hopper-v4", "random", seed, "same")
        _write_done(layout, job, wall_s=1.0, records=[{"online_steps": 300, "normalized_score": score, "return": 9.0}])
    # A finished job of other settings stays out of the report.
    stale = Job("online", "sac", "Hopper-v4", "random", 2, "same")
    _write_done(layout, stale, wall_s=1.0, records=[{"online_steps": 300, "normalized_score": 90.0, "return": 9.0}])
    with open(os.path.join(layout.job_dir(stale), "done.json")) as file:
        done = json.load(file)
    done["settings_hash"] = "0" * 40
    with open(os.path.join(layout.job_dir(stale), "done.json"), "w") as file:
        json.dump(done, file)
    with open(os.path.join(layout.root, "REPORT.md"), "w") as file:
        file.write("# old\n\nCommand: `python -m sb3_hip3.benchmark --preset smoke --only hopper-random`\n")

    assert main(["--preset", "smoke", "--out", str(tmp_path), "--report-only"]) == 0
    report = open(os.path.join(layout.root, "REPORT.md")).read()
    assert "Command: `python -m sb3_hip3.benchmark --preset smoke --only hopper-random`" in report
    assert "5.0 ± 1.4 (n=2)" in report and "90.0" not in report
    assert set(pd.read_csv(os.path.join(layout.root, "runs.csv"))["seed"]) == {0, 1}
    # Nothing ran: no artifacts, no new job folder.
    assert not os.path.exists(os.path.join(layout.root, "artifacts"))
    assert sorted(os.listdir(os.path.join(layout.root, "jobs"))) == sorted(
        Job("online", "sac", "Hopper-v4", "random", s, "same").name for s in (0, 1, 2)
    )
    assert "5.0" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["--preset", "smoke", "--out", str(tmp_path / "empty"), "--report-only"])


def test_an_ablation_report_weighs_its_variants_against_the_grids_runs(tmp_path):
    def finish(layout, job, score):
        records = [{"online_steps": 300, "normalized_score": score, "return": 10 * score}]
        _write_done(layout, job, wall_s=1.0, records=records)

    grid = Layout(str(tmp_path / "smoke"), None, "smoke", results_root=str(tmp_path))
    ablation = Layout(str(tmp_path / "smoke-ablation-targets"), None, "smoke", results_root=str(tmp_path))
    for seed, score in ((0, 10.0), (1, 14.0)):
        finish(grid, Job("online", "hip3", "Hopper-v4", "random", seed, "novel"), score)
        bounded = (("mosaic_kwargs", "dict(bounded_targets=True)"),)
        finish(ablation, Job("online", "hip3", "Hopper-v4", "random", seed, "novel", "targets=bounded", bounded), 30.0)
    # A grid run of a cell the ablation did not run, and one of another method: neither is the default variant's.
    finish(grid, Job("online", "hip3", "Hopper-v4", "random", 0, "same"), 50.0)
    finish(grid, Job("online", "sac", "Hopper-v4", "random", 0, "novel"), 70.0)

    runs = collect_runs(ablation)
    write_report(ablation, runs, "smoke", "targets")
    report = open(os.path.join(ablation.root, "REPORT.md")).read()
    assert "| Hopper-v4 | random | novel | **30.0 ± 0.0 (n=2)** | 12.0 ± 2.8 (n=2) |" in report
    assert "`hip3[targets=plain]`: the grid's runs" in report and "50.0" not in report and "70.0" not in report
    assert "hip3[targets=plain] has the best mean in 0 of 1 cells" in report
    # runs.csv keeps this folder's own runs.
    assert set(pd.read_csv(os.path.join(ablation.root, "runs.csv"))["method"]) == {"hip3[targets=bounded]"}

    # Where the ablation ran its default variant, its own runs stand and the grid's are not added.
    finish(ablation, Job("online", "hip3", "Hopper-v4", "random", 0, "novel", "targets=plain"), 20.0)
    write_report(ablation, collect_runs(ablation), "smoke", "targets")
    report = open(os.path.join(ablation.root, "REPORT.md")).read()
    assert "20.0 ± n/a (n=1)" in report and "the grid's runs" not in report


def test_summary_over_the_last_evaluations_and_the_standing_sentences(tmp_path):
    rows = []
    for method, seed, scores in (("hip3", 0, [0, 10, 20, 30]), ("hip3", 1, [0, 20, 30, 40]), ("sac", 0, [0, 5, 5, 50])):
        rows += [
            {"method": method, "env": "Hopper-v4", "dataset": "random", "task": "same", "seed": seed, "online_steps": step,
             "normalized_score": score, "return": 0.0, "wall_s": 1.0}
            for step, score in zip((0, 1000, 2000, 3000), scores)
        ]  # fmt: skip
    runs = pd.DataFrame(rows)
    final = summary_table(runs).set_index("method")
    assert final.loc["hip3", "mean"] == 35 and final.loc["sac", "mean"] == 50 and final.loc["hip3", "count"] == 2
    last3 = summary_table(runs, last=3).set_index("method")
    assert last3.loc["hip3", "mean"] == 25 and last3.loc["sac", "mean"] == 20
    ablation = runs.assign(method=runs["method"].map({"hip3": "hip3[with pool]", "sac": "hip3[without pool]"}))
    write_report(Layout(str(tmp_path), None, "smoke"), ablation, "smoke", "pool")
    report = open(os.path.join(tmp_path, "REPORT.md")).read()
    assert "Why, from measurements" not in report
    with open(os.path.join(tmp_path, "FINDINGS.md"), "w") as file:
        file.write("The pool's best policy is deployed throughout: its copy falls within 300 steps.\n")
    write_report(Layout(str(tmp_path), None, "smoke"), ablation, "smoke", "pool")
    with_findings = open(os.path.join(tmp_path, "REPORT.md")).read()
    assert with_findings.index("copy falls within 300 steps") < with_findings.index("## Budgets")
    # An ablation's verdicts are about HiP3 as the preset configures it against its variants.
    assert default_variant("k", "Hopper-v4", "mini") == "K=1" and default_variant("k", "Hopper-v4", "paper") == "K=5"
    assert default_variant("psi", "Hopper-v4", "paper") == "psi=-0.999"
    assert (
        "## Where hip3[with pool] wins and where it loses" in report
        and f"Code revisions: hip3 {METHOD_REVISIONS['hip3']} (online {ONLINE_REVISIONS['hip3']})." in report
    )
    standing = "\n".join(hip3_standing(summary_table(runs)))
    # sac has one seed: no spread to weigh the margin against, so the verdict is not called clear.
    assert "hip3 loses" in standing and "not a clear result" in standing and "± n/a (n=1)" in standing
    # Equal means (a variant that chose the same policy in every seed) are a tie, not a loss.
    tied = pd.DataFrame(
        [{"env": "Hopper-v4", "dataset": "random", "task": "novel", "method": m, "mean": 24.1, "std": 6.8, "count": 3}
         for m in ("hip3", "hip3[other]")]
    )  # fmt: skip
    assert "hip3 ties (24.1 ± 6.8 (n=3) vs hip3[other]" in "\n".join(hip3_standing(tied))
    # A cell only the baselines have finished is counted as waiting, not as a loss.
    waiting = pd.concat([tied, tied.assign(task="same", method=["sac", "mbpo"])])
    assert "hip3 has the best mean in 0 of 1 cells, by more than the seeds' spread in 0 (1 of the table's 2 cells wait" in (
        "\n".join(hip3_standing(waiting))
    )
    assert "No cell has finished runs of both hip3 and another method yet." in hip3_standing(tied[tied["method"] == "hip3"])


def test_an_ablations_pools_are_reported_per_variant(tmp_path):
    layout = Layout(str(tmp_path), None, "smoke")
    for variant, returns in (("ascent=mgda", (10.0, 30.0)), ("ascent=unit", (5.0, 7.0))):
        overrides = () if variant == "ascent=mgda" else (("mosaic_kwargs", "dict(ascent_scale='unit')"),)
        job = Job("offline", "hip3", "Hopper-v4", "random", 0, variant=variant, overrides=overrides)
        records = [
            {"policy": f"p{i}", "v1": v1, "J_r": v1, "real_return": r} for i, (v1, r) in enumerate(zip((0.2, 0.8), returns))
        ]
        os.makedirs(layout.job_dir(job))
        with open(os.path.join(layout.job_dir(job), "done.json"), "w") as file:
            json.dump({"job": dataclasses.asdict(job), "settings_hash": settings_hash(job, "smoke"), "records": records}, file)
    summary = pool_summary(collect_pools(layout)).set_index("method")
    # Two pools of two policies each, not one pool of four.
    assert summary.loc["hip3[ascent=mgda]", "real return max"] == 30.0 and summary.loc["hip3[ascent=unit]", "policies"] == 2


def test_an_ablation_of_the_dyna_engine_runs_for_the_model_based_baselines_too(tmp_path):
    layout = Layout(str(tmp_path / "mini-ablation-rollouts"), None, "mini", results_root=str(tmp_path))
    online = plan("mini", CELL, ("same",), (0,), ("hip3", "sac", "mbpo"), "rollouts", layout)[-1]
    variants = list(ABLATIONS["rollouts"])
    assert [(job.method, job.variant) for job in online] == [(m, v) for m in ("hip3", "mbpo") for v in variants]
    # Another ablation is HiP3's alone, whatever the methods asked.
    assert {job.method for job in plan("mini", CELL, ("same",), (0,), ("hip3", "mbpo"), "k", layout)[-1]} == {"hip3"}
    mbpo = [job for job in online if job.method == "mbpo"]
    # MBPO reads the key: each variant is another run ...
    assert len({settings_hash(job, "mini") for job in mbpo}) == len(variants)
    # ... and the variant at mini's own value is the grid's MBPO run, copied rather than run again.
    grid = Layout(str(tmp_path / "mini"), None, "mini", results_root=str(tmp_path))
    grid_job = dataclasses.replace(mbpo[0], variant="", overrides=())
    key = "online_rollout_batch_size"
    assert preset_settings("Hopper-v4", "mini")[key] == dict(mbpo[0].overrides)[key]
    _write_result(grid, grid_job, settings_hash(grid_job, "mini"), {"online_steps": 10_000, "normalized_score": 3.0})
    assert finished_twin(mbpo[0], layout) == (grid_job, grid.job_dir(grid_job))
    assert finished_twin(mbpo[2], layout) is None


def _write_run_on_pool(layout, job, digest):
    _write_result(layout, job, settings_hash(job, layout.preset), {"online_steps": 300, "normalized_score": 1.0})
    path = os.path.join(layout.job_dir(job), "done.json")
    with open(path) as file:
        result = json.load(file)
    with open(path, "w") as file:
        json.dump({**result, "pool_digest": digest}, file)


def test_an_online_result_belongs_to_the_pool_it_ran_on(tmp_path):
    grid = Layout(str(tmp_path / "smoke"), None, "smoke", results_root=str(tmp_path))
    online = plan("smoke", CELL, ("same",), (0,), ("hip3",), None, grid)[-1][0]
    offline = Job("offline", "hip3", "Hopper-v4", "random", 0)
    # No offline result here: nothing to hold a run against.
    assert pool_digest(online, grid) is None
    _write_result(grid, offline, settings_hash(offline, "smoke"), {"policy": "ref0-plus-0", "real_return": 10.0})
    first = pool_digest(online, grid)
    _write_run_on_pool(grid, online, first)
    assert has_current_result(online, grid)
    # The pool rebuilt with the same settings into another pool (another machine): the run is not of it any more.
    _write_result(grid, offline, settings_hash(offline, "smoke"), {"policy": "ref0-plus-0", "real_return": 12.0})
    second = pool_digest(online, grid)
    assert second != first and not has_current_result(online, grid)
    # A result that names no pool (made before runs recorded theirs) stays current.
    _write_result(grid, online, settings_hash(online, "smoke"), {"online_steps": 300, "normalized_score": 1.0})
    assert has_current_result(online, grid)
    # An ablation's run of the grid's settings is the grid's only where it ran on the grid's pool.
    os.remove(os.path.join(grid.job_dir(online), "done.json"))
    bandits = Layout(str(tmp_path / "smoke-ablation-bandit"), None, "smoke", results_root=str(tmp_path))
    name, overrides = next(iter(ABLATIONS["bandit"].items()))
    linucb = dataclasses.replace(online, variant=name, overrides=tuple(sorted(overrides.items())))
    _write_run_on_pool(bandits, linucb, first)
    assert finished_twin(online, grid) is None
    _write_run_on_pool(bandits, linucb, second)
    assert finished_twin(online, grid) == (linucb, bandits.job_dir(linucb))
