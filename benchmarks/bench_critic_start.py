"""
Where MOSAIC's critics start, and what the stage logic reads while they converge: one benchmark pool's reference
vectors retrained with their critics' outputs starting at 0 (SB3's initialization, as the pool was trained) and at
the data's mean discounted returns.

Why: a critic's target network follows its critic at rate tau, so a discounted value converges with a time constant
of about ``1 / (tau (1 - gamma))`` updates: 5,000 at tau 0.02, more than the 4,000 a mini reference vector gets. Until
then the normalized J that chooses the stage (correction or ascent) and the lagging objective is pulled toward the
image of Q = 0, ``(-lo_r / (hi_r - lo_r), -lo_u / (hi_u - lo_u))``, which depends on where the data's rewards and
u_hat lie, not on the policy. The second variant (HiP3's ``critic_init="data"``: MOSAIC's ``initial_q``) starts each
critic's output at ``H x mean`` of its per-step signal over the dataset sample that sets the objective scale
(``sb3_hip3.hip3.scale.dataset_mean_returns``): the value of the data's average policy, which the normalized space
maps inside [0, 1]; the Bellman fixed point is unchanged.

Each run is the pool's own reference-vector job (its ``job.json``: the same settings, seed and budget) in a fresh
folder, on the pool's ensemble and start states. Per run: the first and last normalized J its critics logged, the
ascent-stage share of its updates, the model-rollout (J_r, J_u) of its last snapshot as the pool scores it, and that
snapshot's real return over deterministic episodes. The ``zero`` rows reproduce the pool's own jobs (a check).

    python benchmarks/bench_critic_start.py --results benchmarks/results --preset mini --cell halfcheetah-random \\
        --data-dir ../shared/datasets --seeds 0 --vectors 0 2 4 --out benchmarks/results/critic_start.md
"""

import argparse
import dataclasses
import json
import os
import tempfile
from typing import Any

import pandas as pd
import torch as th
from bench_critic_ascent import real_return, write_table
from pool_artifacts import add_cell_arguments, markdown_head, parse_cell

from sb3_hip3.data import load_dataset
from sb3_hip3.dynamics import ProbabilisticEnsemble
from sb3_hip3.hip3.offline import ReferenceVectorJob, run_reference_vector_job
from sb3_hip3.hip3.scale import dataset_mean_returns
from sb3_hip3.mosaic import MOSAIC
from sb3_hip3.mosaic.objectives import ObjectiveScale


def run_variant(
    recorded: dict[str, Any], offline_dir: str, initial_q: tuple[float, float] | None, job_dir: str
) -> dict[str, Any]:
    """A reference-vector job as ``recorded``, its critics at MOSAIC's ``initial_q``, in ``job_dir``: log, last snapshot."""
    names = {item.name for item in dataclasses.fields(ReferenceVectorJob)}
    settings = {key: value for key, value in recorded.items() if key in names}
    if initial_q is not None:
        settings["mosaic_kwargs"] = {**settings["mosaic_kwargs"], "initial_q": initial_q}
    for key in ("reference_vector", "plus", "minus"):
        settings[key] = tuple(settings[key])
    model_dir = os.path.join(os.path.dirname(offline_dir), "model")
    job = ReferenceVectorJob(
        **settings,
        job_dir=job_dir,
        ensemble_path=os.path.join(model_dir, "ensemble.pt"),
        start_states_path=os.path.join(model_dir, "start_states.npy"),
        device="cpu",
    )
    records = run_reference_vector_job(job)
    log = pd.read_csv(os.path.join(job_dir, "logs", "progress.csv"))
    last = records[-1]
    return {
        "log": log,
        "objectives": last["objectives"],
        "model": MOSAIC.load(os.path.join(job_dir, last["path"]), device="cpu"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_cell_arguments(parser)
    parser.add_argument("--vectors", type=int, nargs="+", default=[0, 2, 4], help="reference-vector indices")
    parser.add_argument("--data-dir", required=True, help="the benchmark's --data-dir (the ready dataset)")
    parser.add_argument("--episodes", type=int, default=3, help="deterministic real episodes per last snapshot")
    args = parser.parse_args()
    th.set_num_threads(1)
    cell = parse_cell(args, args.preset)
    lines = markdown_head(f"Where MOSAIC's critics start ({args.preset}, {args.cell})", __doc__)
    for seed in args.seeds:
        lines += seed_table(cell, os.path.join(args.data_dir, f"{args.cell}.npz"), seed, args.vectors, args.episodes)
    write_table(lines, args.out, append=False)


def seed_table(cell: Any, dataset_path: str, seed: int, vectors: list[int], episodes: int) -> list[str]:
    """The rows of one pool (seed): each of ``vectors`` retrained from both critic starts."""
    offline_dir = os.path.join(cell.offline_dir(seed), "offline")
    with open(os.path.join(offline_dir, f"ref{vectors[0]}", "job.json")) as file:
        mosaic_kwargs = json.load(file)["mosaic_kwargs"]
    ensemble = ProbabilisticEnsemble.load(os.path.join(os.path.dirname(offline_dir), "model", "ensemble.pt"), device="cpu")
    scale = ObjectiveScale(mosaic_kwargs["reward_bounds"], mosaic_kwargs["utility_bounds"], mosaic_kwargs["horizon"])
    # What HiP3(critic_init="data") computes: the scale's sample is drawn with the pool's seed.
    dataset = load_dataset(dataset_path, env_id=cell.env_id)
    q_r, q_u = dataset_mean_returns(ensemble, dataset, scale, mosaic_kwargs["kappa"], seed)
    (lo_r, hi_r), (lo_u, hi_u), horizon = scale.reward_bounds, scale.utility_bounds, scale.horizon
    lines = [
        "",
        f"## Seed {seed}",
        "",
        f"Q = 0 maps to J = ({-lo_r / (hi_r - lo_r):.2f}, {-lo_u / (hi_u - lo_u):.2f}); the data's mean returns, Q = "
        f"({q_r:.1f}, {q_u:.1f}), to J = ({(q_r / horizon - lo_r) / (hi_r - lo_r):.2f}, "
        f"{(q_u / horizon - lo_u) / (hi_u - lo_u):.2f}).",
        "",
        "| vector | v1 | critics start | critic J first | critic J last | last Psi | ascent share | "
        "rollout (J_r, J_u) of the last snapshot | its real return |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for index in vectors:
        with open(os.path.join(offline_dir, f"ref{index}", "job.json")) as file:
            recorded = json.load(file)
        for label, initial_q in (("zero", None), ("data", (q_r, q_u))):
            with tempfile.TemporaryDirectory() as job_dir:
                run = run_variant(recorded, offline_dir, initial_q, job_dir)
            log = run["log"]
            first, last = log.iloc[0], log.iloc[-1]
            ret = real_return(run["model"], cell.env_id, episodes)
            lines.append(
                f"| ref{index} | {recorded['reference_vector'][0]:.2f} | {label} | "
                f"({first['train/J_r']:.2f}, {first['train/J_u']:.2f}) | ({last['train/J_r']:.2f}, {last['train/J_u']:.2f}) | "
                f"{last['train/psi']:.3f} | {log['train/stage'].mean():.2f} | "
                f"({run['objectives'][0]:.1f}, {run['objectives'][1]:.1f}) | {ret:.0f} |"
            )
            print(lines[-1], flush=True)
    return lines


if __name__ == "__main__":
    main()
