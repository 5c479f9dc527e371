"""
Does a pool policy fine-tune better when MOSAIC's ascent steps at full strength? One reference vector's offline job
of a benchmark pool, rerun with changed MOSAIC settings, and one of its snapshots fine-tuned by MOPO + MBPO's online
learner (``bench_online_swap.fine_tune``), next to the pool's own snapshot (a variant without overrides).

In the ascent stage MGDA's min-norm weights on ``(grad G_r, grad G_u)`` shrink as the gradients conflict, while SAC's
entropy bonus keeps weight one (``MOSAIC``'s ``ascent_scale``): on midi Hopper medium-replay ``abs(w_r) + abs(w_u)`` is
~0.01 (median over the ascent blocks), and the temperature falls with it (to 0.0002-0.0004 in MOSAIC's
reward-range units). Against its critics the actor so follows an effective temperature of about
``alpha / (abs(w_r) + abs(w_u))`` times the reward range, 60-90 times the ``alpha`` it hands over
(``MOSAIC.to_sac``), and online SAC, which climbs ``Q_r`` at weight one, starts from a policy that is not its
critic's. MOPO's actor, trained by SAC at weight one, is (``bench_online_swap.py``). ``ascent_scale="unit"`` steps
at the correction stage's strength.

Per variant and seed: the job's ascent weights as ``bench_action_gradient.py`` reads them (the share of its blocks in
the ascent stage, there the median ``abs(w_r) + abs(w_u)``, the last block's alpha in reward-range units), the
temperature the actor was so trained at against its critics (``alpha x reward range / weight``), the snapshot's
temperature in reward units as handed over, then its normalized score on the ``--task`` env at each evaluation of
the fine-tuning (step 0: before any update). Jobs resume in ``--work``.

    python benchmarks/bench_ascent_start.py --results benchmarks/results --preset midi --cell hopper-medium-replay \\
        --seeds 0 --job ref2 --snapshot ref2-plus-0 --variants "built=dict()" "unit=dict(ascent_scale='unit')" \\
        --work /tmp/ascent-start --out benchmarks/results/ascent_start-midi-medium-replay.md
"""

import argparse
import json
import os

import pandas as pd
import torch as th
from bench_action_gradient import job_ascent_weights
from bench_critic_ascent import write_table
from bench_online_swap import fine_tune
from pool_artifacts import add_cell_arguments, markdown_head, parse_cell

from sb3_hip3.hip3.offline import ReferenceVectorJob, run_reference_vector_job
from sb3_hip3.hyperparameters import parse_kwargs
from sb3_hip3.mosaic import MOSAIC


def variant_job(recorded_dir: str, work_dir: str, overrides: dict[str, object]) -> ReferenceVectorJob:
    """The job recorded in ``recorded_dir`` (its ``job.json``), in ``work_dir``, with MOSAIC's kwargs overridden."""
    with open(os.path.join(recorded_dir, "job.json")) as file:
        recorded = json.load(file)
    run_dir = os.path.dirname(os.path.dirname(recorded_dir))
    recorded["mosaic_kwargs"] = {**recorded["mosaic_kwargs"], **overrides}
    recorded["reference_vector"], recorded["plus"], recorded["minus"] = (
        tuple(recorded[key]) for key in ("reference_vector", "plus", "minus")
    )
    return ReferenceVectorJob(
        **recorded,
        job_dir=work_dir,
        ensemble_path=os.path.join(run_dir, "model", "ensemble.pt"),
        start_states_path=os.path.join(run_dir, "model", "start_states.npy"),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_cell_arguments(parser)
    parser.add_argument("--job", required=True, help="the pool's reference-vector job, e.g. ref2")
    parser.add_argument("--snapshot", required=True, help="the job's snapshot to fine-tune, e.g. ref2-plus-0")
    parser.add_argument("--variants", nargs="+", required=True, help="name=dict(...) of MOSAIC kwargs overrides")
    parser.add_argument("--task", choices=("same", "novel"), default="novel")
    parser.add_argument("--timesteps", type=int, default=10000)
    parser.add_argument("--eval-freq", type=int, default=1000)
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--work", required=True, help="folder of the rerun jobs (they resume there)")
    args = parser.parse_args()
    th.set_num_threads(1)
    cell = parse_cell(args)
    variants = {}
    for spec in args.variants:
        name, _, overrides = spec.partition("=")
        variants[name] = parse_kwargs(overrides, name)
    csv_path = os.path.splitext(args.out)[0] + ".csv"
    rows = pd.read_csv(csv_path).to_dict("records") if os.path.exists(csv_path) else []
    done = {(row["variant"], row["seed"]) for row in rows}
    for seed in args.seeds:
        recorded_dir = os.path.join(cell.offline_dir(seed), "offline", args.job)
        for name, overrides in variants.items():
            if (name, seed) in done:
                continue
            # No overrides: the pool's own job, finished where it was built (read, not retrained).
            work_dir = os.path.join(args.work, f"seed{seed}", name, args.job) if overrides else recorded_dir
            job = variant_job(recorded_dir, work_dir, overrides)
            records = {record["name"]: record for record in run_reference_vector_job(job)}
            weights = job_ascent_weights(job.job_dir)
            mosaic = MOSAIC.load(records[args.snapshot]["path"], device="cpu")
            reward_scale = mosaic.reward_scale()
            summary = {
                "variant": name,
                "seed": seed,
                "ascent share": weights["ascent_share"],
                "ascent weight": weights["ascent_weight"],
                "alpha last": weights["alpha_last"],
                "alpha x range / weight": weights["alpha_last"] * reward_scale / weights["ascent_weight"],
                "alpha handed over": float(th.exp(mosaic.log_ent_coef.detach()).item()) * reward_scale,
            }
            records_online = fine_tune(mosaic.to_sac(), cell, seed, args.task, args.timesteps, args.eval_freq, args.episodes)
            for record in records_online:
                rows.append({**summary, **{key: record[key] for key in ("online_steps", "normalized_score")}})
            pd.DataFrame(rows).to_csv(csv_path, index=False)
    frame = pd.DataFrame(rows)
    keys = ["variant", "seed", "ascent share", "ascent weight", "alpha last", "alpha x range / weight", "alpha handed over"]
    table = frame.pivot_table(index=keys, columns="online_steps", values="normalized_score", sort=False)
    title = f"MOSAIC's ascent strength and the online start ({args.preset}, {args.cell}, {args.snapshot}, {args.task} task)"
    lines = [*markdown_head(title, __doc__), "", "Normalized score at each real step of the fine-tuning:", ""]
    lines.append("| " + " | ".join(keys) + " | " + " | ".join(str(int(step)) for step in table.columns) + " |")
    lines.append("|" + "---|" * (len(keys) + len(table.columns)))
    for index, values in table.iterrows():
        head = [str(index[0]), str(index[1]), *(f"{value:.3g}" for value in index[2:])]
        lines.append("| " + " | ".join(head) + " | " + " | ".join(f"{value:.1f}" for value in values) + " |")
    write_table(lines, args.out, append=False)


if __name__ == "__main__":
    main()
