"""
The results of a benchmark's finished jobs: ``runs.csv``, ``pools.csv``, ``switch.csv``, the learning curves and
``REPORT.md`` (mean +- std per cell, where HiP3 wins and loses, the pools and the switch, the budgets).
"""

import os
from typing import Any

import numpy as np
import pandas as pd

from sb3_hip3.benchmark.protocol import ABLATIONS, SWITCH_METHODS
from sb3_hip3.benchmark.settings import METHOD_REVISIONS, ONLINE_REVISIONS, budget, preset_settings
from sb3_hip3.benchmark.store import Layout, finished_results, grid_results_as_variant
from sb3_hip3.common.evaluation import SWITCH_STEPS
from sb3_hip3.common.families import env_family
from sb3_hip3.common.io import write_text_atomically
from sb3_hip3.hip3.diagnostics import POOL_COLUMNS

SWITCH_COLUMNS = ("method", "env", "dataset", "task", "seed", "online_steps", "normalized_score")
RUN_COLUMNS = ("method", "env", "dataset", "task", "seed", "online_steps", "normalized_score", "return", "wall_s")


def _write_csv(layout: Layout, table: pd.DataFrame, name: str) -> None:
    write_text_atomically(os.path.join(layout.root, name), table.to_csv(index=False))


def collect_pools(layout: Layout) -> pd.DataFrame:
    """
    One row per pool policy of every finished HiP3 / LS-pool offline job, written to ``pools.csv``; an ablation
    variant's pool is labelled ``method[variant]``, as in ``switch.csv``.
    """
    rows = []
    for result in finished_results(layout, "offline"):
        job = result["job"]
        method = job["method"] if not job["variant"] else f"{job['method']}[{job['variant']}]"
        for record in result["records"]:
            rows.append({"method": method, "env": job["env_id"], "dataset": job["dataset"], "seed": job["seed"], **record})
    pools = pd.DataFrame(rows, columns=["method", "env", "dataset", "seed", *POOL_COLUMNS])
    _write_csv(layout, pools, "pools.csv")
    return pools


def collect_switch(layout: Layout) -> pd.DataFrame:
    """
    ``switch.csv``: the score of every fine-tuned method at the switch (learner step 0, before any update) and at the
    :data:`~sb3_hip3.common.evaluation.SWITCH_STEPS` after it; ``online_steps`` counts from the switch (HiP3's top-K
    rollouts, which update nothing, come before it).
    """
    rows = []
    points = {0, *SWITCH_STEPS}
    for result in finished_results(layout, "online"):
        job = result["job"]
        if job["method"] not in SWITCH_METHODS:
            continue
        method = job["method"] if not job["variant"] else f"{job['method']}[{job['variant']}]"
        for record in result["records"]:
            if record.get("learner_steps") in points:
                cell = {key: job[key] for key in ("dataset", "task", "seed")}
                rows.append({"method": method, "env": job["env_id"], **cell, "online_steps": record["learner_steps"],
                             "normalized_score": record["normalized_score"]})  # fmt: skip
    switch = pd.DataFrame(rows, columns=list(SWITCH_COLUMNS))
    _write_csv(layout, switch, "switch.csv")
    return switch


def pool_summary(pools: pd.DataFrame) -> pd.DataFrame:
    """
    Per pool (method, env, dataset, seed): its size, the Spearman correlation of J_r with v1 (do the reference vectors
    steer?), the range of real returns (do the policies differ?) and the critics' ``Q_r(s0)`` over the real
    discounted return (are they right at the switch? 1 is exact).
    """
    rows = []
    for (method, env, dataset, seed), pool in pools.groupby(["method", "env", "dataset", "seed"]):
        rows.append(
            {
                "method": method, "env": env, "dataset": dataset, "seed": seed, "policies": len(pool),
                "spearman(v1, J_r)": round(float(pool["v1"].corr(pool["J_r"], method="spearman")), 2),
                "real return min": round(float(pool["real_return"].min()), 1),
                "real return max": round(float(pool["real_return"].max()), 1),
                "Q_r(s0) / discounted return": round(float((pool["q_r_s0"] / pool["discounted_return"]).median()), 2),
            }
        )  # fmt: skip
    return pd.DataFrame(rows)


def switch_summary(switch: pd.DataFrame) -> pd.DataFrame:
    """Mean normalized score over seeds at each step after the switch, and its lowest share of the step-0 score."""
    table = switch.pivot_table(
        index=["method", "env", "dataset", "task"], columns="online_steps", values="normalized_score", aggfunc="mean"
    )
    start = table[0] if 0 in table.columns else np.nan
    table["lowest / step 0"] = (table.drop(columns=[0], errors="ignore").min(axis=1) / start).round(2)
    return table.round(1).reset_index()


def _run_rows(result: dict[str, Any], method: str) -> list[dict[str, Any]]:
    """The :data:`RUN_COLUMNS` rows of one finished online job's evaluations, labelled ``method``."""
    job = result["job"]
    return [
        {
            "method": method,
            "env": job["env_id"],
            "dataset": job["dataset"],
            "task": job["task"],
            "seed": job["seed"],
            "online_steps": record["online_steps"],
            "normalized_score": record["normalized_score"],
            "return": record["return"],
            "wall_s": result["wall_s"],
        }
        for record in result["records"]
    ]


def collect_runs(layout: Layout) -> pd.DataFrame:
    """Every evaluation of every finished online job, written to ``runs.csv`` (atomically)."""
    rows = []
    for result in finished_results(layout, "online"):
        job = result["job"]
        rows += _run_rows(result, job["method"] if not job["variant"] else f"{job['method']}[{job['variant']}]")
    runs = pd.DataFrame(rows, columns=list(RUN_COLUMNS))
    _write_csv(layout, runs, "runs.csv")
    return runs


def grid_runs_as_default(layout: Layout, runs: pd.DataFrame, ablation: str) -> pd.DataFrame:
    """
    The grid's runs of each method of ``runs``, labelled as ``ablation``'s default variant (:func:`default_variant`),
    in the cells of ``runs`` that hold no run of that method and variant: the variant's settings are the grid's, so
    an ablation runs only its other variants and its REPORT weighs them against the grid's runs
    (:func:`grid_results_as_variant`).
    """
    rows: list[dict[str, Any]] = []
    cells = set(zip(runs["env"], runs["dataset"], runs["task"]))
    present = set(zip(runs["method"], runs["env"], runs["dataset"], runs["task"]))
    methods = {label.split("[")[0] for label in runs["method"]}
    for env_id in sorted(set(runs["env"])):
        variant = default_variant(ablation, env_id, layout.preset)
        for result in grid_results_as_variant(layout, variant, ABLATIONS[ablation][variant]):
            job = result["job"]
            cell = (job["env_id"], job["dataset"], job["task"])
            label = f"{job['method']}[{variant}]"
            if job["method"] in methods and cell[0] == env_id and cell in cells and (label, *cell) not in present:
                rows += _run_rows(result, label)
    return pd.DataFrame(rows, columns=list(RUN_COLUMNS))


def summary_table(runs: pd.DataFrame, last: int = 1) -> pd.DataFrame:
    """
    Normalized score per (env, dataset, task) x method over seeds: mean, sample std and number of seeds.

    :param last: each seed's score is the mean of its last ``last`` evaluations (1: the final score, as the paper).
    """
    keys = ["method", "env", "dataset", "task", "seed"]
    per_seed = runs.sort_values("online_steps").groupby(keys).tail(last).groupby(keys)["normalized_score"].mean()
    grouped = per_seed.reset_index().groupby(["env", "dataset", "task", "method"])["normalized_score"]
    return grouped.agg(["mean", "std", "count"]).reset_index()


def _revision(method: str) -> str:
    """A method's code revision as the report states it: ``3``, or ``3 (online 1)`` once its online stage changed alone."""
    online = ONLINE_REVISIONS.get(method, 0)
    return f"{METHOD_REVISIONS[method]}" + (f" (online {online})" if online else "")


def _markdown_table(table: pd.DataFrame) -> list[str]:
    """One row per cell, one column per method, ``mean ± std (n)``, the best mean of the row in bold."""
    methods = sorted(table["method"].unique())
    lines = ["| env | dataset | task | " + " | ".join(methods) + " |", "|---|---|---|" + "---|" * len(methods)]
    for (env, dataset, task), cell in table.groupby(["env", "dataset", "task"]):
        best = cell["mean"].max()
        entries = []
        for method in methods:
            row = cell[cell["method"] == method]
            if row.empty:
                entries.append("-")
                continue
            text = _mean_std(row.iloc[0])
            entries.append(f"**{text}**" if row["mean"].iloc[0] == best and len(cell) > 1 else text)
        lines.append(f"| {env} | {dataset} | {task} | " + " | ".join(entries) + " |")
    return lines


def _plain_table(table: pd.DataFrame) -> list[str]:
    """A data frame as a markdown table, values as they are."""
    lines = ["| " + " | ".join(str(column) for column in table.columns) + " |", "|" + "---|" * len(table.columns)]
    return lines + ["| " + " | ".join(str(value) for value in row) + " |" for row in table.itertuples(index=False)]


def _mean_std(row: pd.Series) -> str:
    """``mean ± std (n=k)``; a single seed has no spread to show."""
    spread = "n/a" if row["count"] < 2 or np.isnan(row["std"]) else f"{row['std']:.1f}"
    return f"{row['mean']:.1f} ± {spread} (n={int(row['count'])})"


def hip3_standing(table: pd.DataFrame, method: str = "hip3") -> list[str]:
    """
    Plain sentences: in which cells ``method`` has the best mean score, by how much it wins or loses against the best
    other method, and whether that margin is larger than the seeds' spread (sample std of both, added).
    """
    lines = [f"## Where {method} wins and where it loses", ""]
    cells = list(table.groupby(["env", "dataset", "task"]))
    wins = clear = compared = 0
    for (env, dataset, task), cell in cells:
        ours, others = cell[cell["method"] == method], cell[cell["method"] != method]
        if ours.empty or others.empty:
            continue
        compared += 1
        mine, best_other = ours.iloc[0], others.loc[others["mean"].idxmax()]
        margin = float(mine["mean"] - best_other["mean"])
        spread = float(np.nan_to_num(mine["std"]) + np.nan_to_num(best_other["std"]))
        resolved = min(mine["count"], best_other["count"]) >= 2 and abs(margin) > spread
        wins += margin > 0
        clear += resolved and margin > 0
        verdict = "wins" if margin > 0 else "ties" if margin == 0 else "loses"
        if resolved:
            caveat = ""
        elif min(mine["count"], best_other["count"]) < 2:
            caveat = "; one seed, not a clear result"
        else:
            caveat = "; within the seeds' spread, not a clear result"
        lines.append(
            f"- {env} {dataset}, {task} task: {method} {verdict} ({_mean_std(mine)} vs {best_other['method']} "
            f"{_mean_std(best_other)}, {margin:+.1f} points{caveat})."
        )
    # A cell without both a run of the method and one of another is no loss: it is not compared yet.
    missing = len(cells) - compared
    pending = f" ({missing} of the table's {len(cells)} cells wait for a finished run of {method} or of another method)"
    standing = (
        f"{method} has the best mean in {wins} of {compared} cells, by more than the seeds' spread in {clear}"
        f"{pending if missing else ''}."
        if compared
        else f"No cell has finished runs of both {method} and another method yet."
    )
    lines.insert(2, standing)
    lines.insert(3, "")
    return lines


def default_variant(ablation: str, env_id: str, preset: str) -> str:
    """The variant of ``ablation`` that is HiP3 as the preset configures it (its overrides are the preset's values)."""
    settings = preset_settings(env_id, preset)
    for name, overrides in ABLATIONS[ablation].items():
        if all(settings.get(key) == value for key, value in overrides.items()):
            return name
    return next(iter(ABLATIONS[ablation]))


#: The hand-written findings of a results folder, quoted in its REPORT.md.
FINDINGS_FILE = "FINDINGS.md"


def write_report(
    layout: Layout,
    runs: pd.DataFrame,
    preset: str,
    ablation: str | None,
    command: str | None = None,
    pools: pd.DataFrame | None = None,
    switch: pd.DataFrame | None = None,
) -> None:
    """
    ``REPORT.md`` with the summary table (best mean per row in bold), the pools' and the switch's summaries, the
    preset folder's :data:`FINDINGS_FILE` when there (what the tables cannot say: why a method wins or loses, with the
    measurements behind it), the budgets, and a learning-curve PNG per cell.
    """
    lines = [f"# Benchmark: preset `{preset}`" + (f", ablation `{ablation}`" if ablation else ""), ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    methods = [] if runs.empty else sorted({label.split("[")[0] for label in runs["method"].unique()})
    revisions = ", ".join(f"{method} {_revision(method)}" for method in methods) or "none"
    lines += [
        "Final D4RL normalized score (mean ± sample std over seeds, n = seeds finished); best mean per row in bold. "
        "Every run below was made with the settings of this checkout (each job's `done.json` holds the hash of the "
        f"settings it read and of its method's code revision; runs of other settings are left out). Code revisions: "
        f"{revisions}.",
        "",
    ]
    if ablation is not None and not runs.empty:
        from_grid = grid_runs_as_default(layout, runs, ablation)
        if not from_grid.empty:
            runs = pd.concat([runs, from_grid], ignore_index=True)
            labels = ", ".join(f"`{label}`" for label in sorted(set(from_grid["method"])))
            lines += [
                f"{labels}: the grid's runs (`{layout.preset}/jobs`, the same settings), not copied here; `runs.csv` "
                "holds this folder's own.",
                "",
            ]
    if runs.empty:
        lines.append("No finished online job yet.")
    else:
        table = summary_table(runs)
        lines += _markdown_table(table)
        # An ablation weighs HiP3 as the preset configures it against its variants.
        focus = "hip3" if ablation is None else f"hip3[{default_variant(ablation, runs['env'].iloc[0], preset)}]"
        lines += ["", *hip3_standing(table, focus)]
        # One evaluation of a few episodes is noisy (a Hopper policy that falls once scores near zero): the same
        # comparison on each seed's last three evaluations.
        lines += ["", "## The same on the mean of each seed's last three evaluations", ""]
        lines += _markdown_table(summary_table(runs, last=3))
        lines += ["", *hip3_standing(summary_table(runs, last=3), focus)[2:]]
        _plot_curves(layout, runs)
    if pools is not None and not pools.empty:
        lines += ["", "## The pools at the switch (`pools.csv`)", ""]
        lines += _plain_table(pool_summary(pools))
    if switch is not None and not switch.empty:
        lines += ["", "## The first online steps (`switch.csv`: mean normalized score over seeds, steps after the switch)", ""]
        lines += _plain_table(switch_summary(switch))
    findings = os.path.join(layout.root, FINDINGS_FILE)
    if os.path.exists(findings):
        with open(findings) as file:
            lines += ["", f"## Why, from measurements (`{FINDINGS_FILE}`, written by hand)", "", file.read().strip()]
    env_id = runs["env"].iloc[0] if not runs.empty else "Hopper-v4"
    preset_budget, paper_budget = budget(preset_settings(env_id, preset)), budget(preset_settings(env_id, "paper"))
    rows = (
        ("offline gradient updates (HiP3: n (Tg + 2 Tl) Te; MOPO and the LS pool the same)", "offline_updates"),
        ("online env steps (top-K rollouts included)", "online_steps"),
        ("updates per env step", "updates_per_step"),
    )
    lines += ["", "## Budgets (every method the same)", "", f"| | `{preset}` | Table 6 (`paper`) |", "|---|---|---|"]
    lines += [f"| {label} | {preset_budget[key]:,} | {paper_budget[key]:,} |" for label, key in rows]
    lines.append("")
    write_text_atomically(os.path.join(layout.root, "REPORT.md"), "\n".join(lines) + "\n")


def rewrite_report(layout: Layout, preset: str, ablation: str | None, command: str | None = None) -> pd.DataFrame:
    """
    Write ``runs.csv``, ``pools.csv``, ``switch.csv``, ``REPORT.md`` and the curves again from the finished jobs alone
    (no job runs): after results were copied in from another clone, or the findings were edited.

    :param command: the command line to quote; default: the one the existing ``REPORT.md`` quotes (the command that
        ran the jobs, which a rewrite does not change).
    :return: the runs table.
    """
    path = os.path.join(layout.root, "REPORT.md")
    if command is None and os.path.exists(path):
        with open(path) as file:
            quoted = [line for line in file if line.startswith("Command: `")]
        command = quoted[0].strip().removeprefix("Command: `").removesuffix("`") if quoted else None
    runs = collect_runs(layout)
    write_report(layout, runs, preset, ablation, command, pools=collect_pools(layout), switch=collect_switch(layout))
    return runs


def _plot_curves(layout: Layout, runs: pd.DataFrame) -> None:
    from sb3_hip3.plots import plot_learning_curves

    for (env, dataset, task), cell in runs.groupby(["env", "dataset", "task"]):
        curves = {method: frame[["seed", "online_steps", "normalized_score"]] for method, frame in cell.groupby("method")}
        path = os.path.join(layout.root, "curves", f"{env_family(env)}-{dataset}-{task}.png")
        os.makedirs(os.path.dirname(path), exist_ok=True)
        plot_learning_curves(curves, path, title=f"{env} {dataset}, {task} task")
