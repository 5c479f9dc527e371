"""
Why the online actor leaves the pool policy at once: at the switch, which way each pool policy's offline critics pull
its action, and how hard.

On dataset states s, at the policy's mean action a = mu(s) (the action box is [-1, 1]), per pool policy: the norms of
the action gradients of ``Q_r`` (what Alg. 1 line 27's actor climbs) and of ``w Q_u`` (the brake that
``online_objective="tradeoff"`` keeps, ``w = MOSAIC.utility_weight()``), their cosine, and the change of ``Q_r`` and of
``w Q_u`` when the action moves to the corner the ``Q_r`` gradient points at (``a' = sign(grad_a Q_r)``): if the
first gain outweighs the second loss, both online objectives drive the actor to saturated actions. Twin critics are
read as SAC's actor reads them (the minimum). Next to them, the offline model's own one-step u_hat (median over the
states) at the policy's action and at that corner: whether the model knows the corner is less sure; and where
``w Q_u`` does fall at the corner, the median multiple of w that would make the corner lose (``gain Q_r / -gain w Q_u``).

And how hard the offline actor followed those critics: per reference vector, from its MOSAIC training log (one row
per block, means over the block's updates; a resumed job's logs joined, ``read_job_log``), the share of blocks in the
ascent stage and there the total weight ``|w_r| + |w_u|`` the step put on ``(grad G_r, grad G_u)`` next to the
entropy bonus's weight one (the correction stage puts 1 on one of them), MGDA's weight on Psi, and the last block's
Psi and alpha. MGDA's weights are ``(beta_r, beta_u) + beta_psi dPsi/dJ`` (``ascent_weights``), and with the cosine
``dPsi/dJ = (v / |v| - Psi J / |J|) / |J|``, which vanishes as J aligns with v. ``--weights-only``: this table alone.

    python benchmarks/bench_action_gradient.py --results benchmarks/results --data-dir ../shared/datasets \\
        --cell hopper-random --seeds 0 1 2 --out benchmarks/results/switch/action-gradient.md
"""

import argparse
import glob
import json
import os
import shlex
import sys

import numpy as np
import pandas as pd
import torch as th
from bench_critic_ascent import write_table
from bench_topk import hip3_pool_path

from sb3_hip3.benchmark import FAMILY_ENV_IDS, Layout
from sb3_hip3.data import load_dataset
from sb3_hip3.dynamics import ProbabilisticEnsemble
from sb3_hip3.hip3.offline import read_job_log
from sb3_hip3.hip3.pool import ParetoPool
from sb3_hip3.mosaic import MOSAIC


def twin_min(critic: th.nn.Module, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """min over the twin critics, shape (batch,)."""
    return th.min(th.cat(critic(observations, actions), dim=1), dim=1)[0]


def action_pull(model: MOSAIC, observations: th.Tensor, ensemble: ProbabilisticEnsemble) -> dict[str, float]:
    """The gradient norms, cosine and corner changes of ``Q_r`` and ``w Q_u`` at the policy's mean action, and u_hat."""
    policy, weight = model.policy, float(model.utility_weight())
    with th.no_grad():
        actions = policy.actor(observations, deterministic=True)
    actions = actions.clone().requires_grad_(True)
    (grad_r,) = th.autograd.grad(twin_min(policy.critic, observations, actions).sum(), actions)
    (grad_u,) = th.autograd.grad(weight * twin_min(policy.critic_u, observations, actions).sum(), actions)
    corner = th.sign(grad_r)
    with th.no_grad():
        gain_r = twin_min(policy.critic, observations, corner) - twin_min(policy.critic, observations, actions)
        gain_u = weight * (twin_min(policy.critic_u, observations, corner) - twin_min(policy.critic_u, observations, actions))
    cosine = th.nn.functional.cosine_similarity(grad_r, grad_u, dim=1)
    falls = gain_u < 0
    multiple = (gain_r[falls] / -gain_u[falls]).median() if bool(falls.any()) else th.tensor(float("nan"))
    u_hat = [th.exp(-ensemble.uncertainty_of(observations, a.detach()) / model.kappa).median() for a in (actions, corner)]
    return {
        "w": weight,
        "mean_abs_action": float(actions.detach().abs().mean()),
        "grad_q_r": float(grad_r.norm(dim=1).mean()),
        "grad_w_q_u": float(grad_u.norm(dim=1).mean()),
        "cosine": float(cosine.mean()),
        "corner_gain_q_r": float(gain_r.mean()),
        "corner_gain_w_q_u": float(gain_u.mean()),
        "corner_wins": float(((gain_r + gain_u) > 0).float().mean()),
        "u_falls": float(falls.float().mean()),
        "w_multiple": float(multiple),
        "u_hat_policy": float(u_hat[0]),
        "u_hat_corner": float(u_hat[1]),
    }


def job_ascent_weights(job_dir: str) -> dict[str, float]:
    """
    One reference-vector job's logged blocks, their share in the ascent stage and there the median
    ``|w_r| + |w_u|``, the median MGDA weight on Psi, and the last block's Psi and alpha (MOSAIC's reward-range units).
    """
    log = read_job_log(os.path.join(job_dir, "logs")).dropna(subset=["train/stage"])
    # A block's row holds means over its updates: stage 1 only when every update was in the ascent stage.
    ascent = log[log["train/stage"] == 1.0]
    totals = (ascent["train/weight_r"].abs() + ascent["train/weight_u"].abs()).to_numpy()
    return {
        "blocks_logged": len(log),
        "ascent_share": len(ascent) / max(len(log), 1),
        "ascent_weight": float(np.median(totals)) if len(totals) else float("nan"),
        "beta_psi": float(ascent["train/beta_psi"].median()) if len(ascent) else float("nan"),
        "psi_last": float(log["train/psi"].iloc[-1]),
        "alpha_last": float(log["train/ent_coef"].iloc[-1]),
    }


def ascent_weight_rows(pool_dir: str) -> list[dict[str, float | str]]:
    """:func:`job_ascent_weights` per reference vector of a HiP3 pool's offline jobs, with its name and v1."""
    rows: list[dict[str, float | str]] = []
    for job_dir in sorted(glob.glob(os.path.join(pool_dir, "offline", "ref*"))):
        with open(os.path.join(job_dir, "job.json")) as file:
            job = json.load(file)
        reference = {"reference": os.path.basename(job_dir), "v1": float(job["reference_vector"][0])}
        rows.append({**reference, **job_ascent_weights(job_dir)})
    return rows


def action_pull_lines(args: argparse.Namespace, env_id: str) -> list[str]:
    """The table of the critics' pull on the action, one row per pool policy of every seed."""
    dataset = load_dataset(os.path.join(args.data_dir, f"{args.cell}.npz"), env_id=env_id)
    rng = np.random.default_rng(0)
    index = rng.choice(len(dataset.observations), size=args.states, replace=False)
    observations = th.as_tensor(dataset.observations[index], dtype=th.float32)
    layout = Layout(os.path.join(args.results, args.preset), None, args.preset)
    rows = []
    for seed in args.seeds:
        ensemble = ProbabilisticEnsemble.load(layout.ensemble_path(env_id, args.cell.split("-", 1)[1], seed), "cpu")
        for entry in ParetoPool.load(hip3_pool_path(args.results, args.preset, args.cell, seed)):
            model = entry.load_model("cpu", MOSAIC)
            assert isinstance(model, MOSAIC)
            rows.append({"seed": seed, "policy": entry.name, "v1": float(entry.reference_vector[0]),
                         **action_pull(model, observations, ensemble)})  # fmt: skip
    lines = [
        f"Means over {args.states} dataset states, one row per pool policy (corner wins: the share of states where "
        "`Q_r + w Q_u` is higher at the corner than at the policy's action):",
        "",
        "| seed | policy | v1 | w | mean abs action | grad Q_r | grad w Q_u | cosine | corner gain Q_r | corner gain w Q_u "
        "| corner wins | u_hat at the action | u_hat at the corner | states where w Q_u falls | w multiple to hold |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in pd.DataFrame(rows).itertuples():
        lines.append(
            f"| {row.seed} | {row.policy} | {row.v1:.2f} | {row.w:.2f} | {row.mean_abs_action:.2f} | {row.grad_q_r:.2f} | "
            f"{row.grad_w_q_u:.2f} | {row.cosine:.2f} | {row.corner_gain_q_r:.2f} | {row.corner_gain_w_q_u:.2f} | "
            f"{row.corner_wins:.2f} | {row.u_hat_policy:.2f} | {row.u_hat_corner:.2f} | {row.u_falls:.2f} | "
            f"{row.w_multiple:.1f} |"
        )
    return [*lines, ""]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", required=True, help="a benchmark results root holding the cell's pools")
    parser.add_argument("--data-dir", help="the benchmark's --data-dir (ready datasets); not with --weights-only")
    parser.add_argument("--preset", default="mini")
    parser.add_argument("--cell", default="hopper-random")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--states", type=int, default=2048, help="dataset states per policy")
    parser.add_argument("--weights-only", action="store_true", help="only the offline actors' weights (the logs)")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    if not args.weights_only and args.data_dir is None:
        parser.error("--data-dir is needed for the critics' pull (or pass --weights-only)")
    th.set_num_threads(1)
    env_id = FAMILY_ENV_IDS[args.cell.split("-", 1)[0]]
    lines = [
        f"# The offline critics' pull on the action at the switch ({args.preset}, {args.cell}, seeds {args.seeds})",
        "",
        *__doc__.strip().splitlines()[:-3],
        f"`{shlex.join(['python', *sys.argv])}`",
        "",
    ]
    if not args.weights_only:
        lines += action_pull_lines(args, env_id)
    lines += [
        "The offline actor's weight on its critics (per reference vector's job, over its logged blocks; ascent weight:"
        " median over its ascent-stage blocks of |w_r| + |w_u|, against the entropy bonus's 1; beta_psi: MGDA's median"
        " weight on Psi there; Psi and alpha at the last block):",
        "",
        "| seed | job | v1 | blocks logged | blocks in ascent | ascent weight | beta_psi | last Psi | last alpha |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for seed in args.seeds:
        pool_dir = os.path.dirname(hip3_pool_path(args.results, args.preset, args.cell, seed))
        for row in ascent_weight_rows(pool_dir):
            weight, beta = ("-" if np.isnan(row[k]) else f"{row[k]:.3g}" for k in ("ascent_weight", "beta_psi"))
            lines.append(
                f"| {seed} | {row['reference']} | {row['v1']:.2f} | {row['blocks_logged']} | {row['ascent_share']:.2f} "
                f"| {weight} | {beta} | {row['psi_last']:.3f} | {row['alpha_last']:.2g} |"
            )
    write_table(lines, args.out, append=False)


if __name__ == "__main__":
    main()
