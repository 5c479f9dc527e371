"""
The benchmark protocol (PROTOCOL.md) as a list of independent, resumable jobs on a local process pool or, with
``--ray``, a Ray cluster.

    python -m sb3_hip3.benchmark --preset mini --data-dir ../shared/datasets --seeds 0 1 2 --jobs 2

Jobs are (method, dataset, task, seed). Offline artifacts (datasets, ensembles, pools, MOPO policies) are computed once
per (dataset, seed) and shared by every method and task that uses them. Every finished job leaves ``done.json`` with a
hash of the settings it ran with and is never rerun while they stay the same; an interrupted benchmark started again
goes on with what is missing, and a job whose settings changed (an edit of a YAML key it reads, its method's
:data:`METHOD_REVISIONS`, for its online jobs alone :data:`ONLINE_REVISIONS`, for the jobs that set an opt-in
setting :data:`SETTING_REVISIONS`) runs again instead of mixing old and
new numbers. Results go to ``<out>/<preset>/``: ``runs.csv`` (one row per evaluation), ``REPORT.md`` (mean +- std of
the final normalized score per cell, the best per row in bold, the budgets next to Table 6's) and one learning-curve
PNG per cell.

Every method gets the same scaled budget, taken from ``hyperparams/hip3.yml``'s preset: the same online env steps
(HiP3's top-K rollouts included), the same updates per env step, the same offline updates where there is an offline
stage, and the same network sizes.

The package, one job per module, each importing only those before it: :mod:`~sb3_hip3.benchmark.protocol` (methods,
cells, ablations, :class:`Job`), :mod:`~sb3_hip3.benchmark.settings` (what a job's result depends on, its hash),
:mod:`~sb3_hip3.benchmark.store` (where files go, which jobs are done), :mod:`~sb3_hip3.benchmark.runners` (what each
job does), :mod:`~sb3_hip3.benchmark.report` (the csvs, curves and ``REPORT.md``), :mod:`~sb3_hip3.benchmark.schedule`
(the plan, and the executor that runs it: processes or Ray) and :mod:`~sb3_hip3.benchmark.cli`.
"""

import sb3_hip3  # noqa: F401  (registers the novel envs)
from sb3_hip3.benchmark.cli import main
from sb3_hip3.benchmark.protocol import (
    ABLATIONS,
    DATASET_FREE_METHODS,
    DEFAULT_METHODS,
    FAMILY_ENV_IDS,
    METHODS,
    PEER_METHODS,
    SWITCH_METHODS,
    TASKS,
    TRACKED_CELLS,
    Job,
)
from sb3_hip3.benchmark.report import (
    RUN_COLUMNS,
    SWITCH_COLUMNS,
    collect_pools,
    collect_runs,
    collect_switch,
    default_variant,
    hip3_standing,
    pool_summary,
    rewrite_report,
    summary_table,
    switch_summary,
    write_report,
)
from sb3_hip3.benchmark.runners import (
    POOL_EPISODES,
    build_hip3,
    execute,
    online_learner_kwargs,
    run_offline_job,
    run_online_job,
)
from sb3_hip3.benchmark.schedule import (
    ablation_variants,
    check_ablation,
    jobs_to_run,
    plan,
    prerequisites,
    run_benchmark,
)
from sb3_hip3.benchmark.settings import (
    METHOD_REVISIONS,
    METHOD_SETTINGS,
    NEUTRAL_SETTINGS,
    ONLINE_ONLY_KEYS,
    ONLINE_REVISIONS,
    SETTING_REVISIONS,
    budget,
    job_settings,
    method_settings,
    offline_updates,
    preset_settings,
    settings_hash,
)
from sb3_hip3.benchmark.store import (
    Layout,
    finished_ensemble_twin,
    finished_results,
    finished_twin,
    has_current_result,
    is_done,
    pool_digest,
    results_folder,
)

__all__ = [
    "ABLATIONS", "DATASET_FREE_METHODS", "DEFAULT_METHODS", "FAMILY_ENV_IDS", "METHODS", "METHOD_REVISIONS",
    "METHOD_SETTINGS", "NEUTRAL_SETTINGS", "ONLINE_ONLY_KEYS", "ONLINE_REVISIONS", "PEER_METHODS", "POOL_EPISODES",
    "RUN_COLUMNS", "SETTING_REVISIONS", "SWITCH_COLUMNS", "SWITCH_METHODS", "TASKS", "TRACKED_CELLS", "Job", "Layout",
    "ablation_variants", "budget", "build_hip3", "check_ablation", "collect_pools", "collect_runs", "collect_switch",
    "default_variant", "execute", "finished_ensemble_twin", "finished_results", "finished_twin", "has_current_result",
    "hip3_standing", "is_done", "job_settings", "jobs_to_run", "main", "method_settings", "offline_updates",
    "online_learner_kwargs", "plan", "pool_digest", "pool_summary", "prerequisites", "preset_settings",
    "results_folder", "rewrite_report", "run_benchmark", "run_offline_job", "run_online_job", "settings_hash",
    "summary_table", "switch_summary", "write_report",
]  # fmt: skip
