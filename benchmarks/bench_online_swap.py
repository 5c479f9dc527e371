"""
Whose online stage learns: offline starts fine-tuned by MOPO + MBPO's online learner, the benchmark's own
(``MBPO.from_offline`` with the preset's ``mopo_mbpo`` settings, on the cell's task env, with the job's seed).

On midi Hopper medium-replay MOPO + MBPO climbs from its offline policy (20.5 -> 59.7, 18.5 -> 78.3) while HiP3's
fine-tuned copies of stronger pool policies fall (``copies-midi-medium-replay.md``). Either what the pool hands over
(the actor, the ``Q_r`` pair trained on the model's reward without an entropy term, the temperature) does not
fine-tune, or HiP3's online stage does not. The starts:

- ``mopo``: the cell's MOPO policy, as the benchmark's ``mopo_mbpo`` job starts (its actor, soft critics of
  ``r_hat - lambda u`` and temperature).
- ``hip3:<name>``: the HiP3 pool policy ``<name>`` as the fine-tuned copies start: its actor, its ``Q_r`` pair and its
  temperature in reward units (``MOSAIC.to_sac``).
- ``new``: a freshly initialized policy of MOPO's architecture (the job's seed) at SAC's initial temperature for
  MOPO's ``ent_coef``; ``new@mopo_sac<n>`` is MOPO's offline stage cut to n updates.
- ``<start>@alpha<x>``: that start with its temperature set to x (reward units); ``<start>@fresh_critic``: with the
  critics (and targets) re-initialized, as a new SAC's, the actor kept; ``<start>@mopo_critic<n>``: with the critics
  re-fit as MOPO's offline stage fits its own, n SAC updates on MOPO's model env (reward ``r_hat - lambda u``, h and
  lambda MOPO's, rollouts acted by the start's policy), the actor and temperature held; ``<start>@mopo_sac<n>``: the
  same n updates training the actor and temperature too (MOPO's offline stage continued from the start);
  ``<start>@held_alpha``: the online learner keeps the start's temperature instead of tuning it (wherever it is
  named). The other modifiers apply in order.

A HiP3 start that climbs here as MOPO's does says the copies are held back by HiP3's online stage; one that falls
here too, by what the pool hands over. Each run is evaluated as the benchmark evaluates (the run's evaluation seed,
deterministic episodes of the task env) every ``--eval-freq`` real steps.

    python benchmarks/bench_online_swap.py --results benchmarks/results --preset midi --cell hopper-medium-replay \\
        --seeds 0 --task novel --starts mopo hip3:ref2-plus-0 hip3:ref2-plus-0@alpha0.2 --timesteps 10000 \\
        --out benchmarks/results/online_swap-midi-medium-replay.md
"""

import argparse
import os
import tempfile
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import pandas as pd
import torch as th
from bench_critic_ascent import write_table
from pool_artifacts import Cell, add_cell_arguments, markdown_head, parse_cell
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor

from sb3_hip3.baselines.mopo import MOPO
from sb3_hip3.benchmark import Job, Layout, online_learner_kwargs
from sb3_hip3.benchmark.runners import mopo_training_kwargs
from sb3_hip3.data import load_dataset
from sb3_hip3.dynamics import ModelEnvVecEnv, ProbabilisticEnsemble
from sb3_hip3.hip3 import HiP3
from sb3_hip3.recipes import learn_online, make_online_learner


def load_start(cell: Cell, seed: int, start: str) -> SAC:
    """The offline SAC a start names (before its ``@`` modifiers), on the CPU."""
    if start == "mopo":
        path = cell.layout.offline_dir(Job("offline", "mopo_mbpo", cell.env_id, cell.kind, seed))
        return MOPO.load(os.path.join(path, "mopo.zip"), device="cpu")
    if start == "new":
        path = cell.layout.offline_dir(Job("offline", "mopo_mbpo", cell.env_id, cell.kind, seed))
        model = MOPO.load(os.path.join(path, "mopo.zip"), device="cpu")
        th.manual_seed(seed)
        fresh = type(model.policy)(model.observation_space, model.action_space, model.lr_schedule, **model.policy_kwargs)
        model.policy.load_state_dict(fresh.state_dict())
        assert model.log_ent_coef is not None and isinstance(model.ent_coef, str), "new starts MOPO's tuned temperature"
        # SB3's tuned temperature starts at 1, or at x for "auto_x".
        initial = float(model.ent_coef.split("_")[1]) if "_" in model.ent_coef else 1.0
        with th.no_grad():
            model.log_ent_coef.fill_(float(np.log(initial)))
        return model
    if start.startswith("hip3:"):
        name = start[len("hip3:") :]
        entries = {entry.name: entry for entry in cell.pool(seed)}
        if name not in entries:
            raise ValueError(f"No pool policy {name!r} in seed {seed}'s pool: {sorted(entries)}")
        return entries[name].load_model("cpu", HiP3.pool_algorithm).to_sac()
    raise ValueError(f"Unknown start {start!r}: 'mopo', 'new' or 'hip3:<pool policy name>'")


def refit_with_mopo(model: SAC, cell: Cell, seed: int, updates: int, data_dir: str, hold_actor: bool = True) -> None:
    """
    ``model`` trained further by ``updates`` of MOPO's offline SAC steps on MOPO's model env: its critics (and
    targets) only, the actor and alpha held (``hold_actor``), or all of it, as MOPO's offline stage continued.
    """
    layout = Layout(cell.layout.root, data_dir, cell.layout.preset)
    dataset = load_dataset(layout.dataset_path(cell.env_id, cell.kind), env_id=cell.env_id)
    job = Job("offline", "mopo_mbpo", cell.env_id, cell.kind, seed)
    kwargs = mopo_training_kwargs(job, layout, cell.layout.preset, dataset, "cpu")
    model_env = ModelEnvVecEnv(
        kwargs["ensemble"], dataset.observations, env_id=cell.env_id, horizon=kwargs["rollout_length"],
        n_envs=kwargs["rollout_batch_size"], seed=seed,
    )  # fmt: skip
    mopo = MOPO("MlpPolicy", model_env, penalty_coef=kwargs["penalty_coef"], seed=seed, device="cpu", **kwargs["sac_kwargs"])
    if mopo.real_ratio > 0:
        mopo.set_dataset(dataset)
    mopo.policy.load_state_dict(model.policy.state_dict())
    assert mopo.log_ent_coef is not None and model.log_ent_coef is not None
    mopo.log_ent_coef.data.copy_(model.log_ent_coef.data)
    if hold_actor:
        # SB3 resets the optimizers' learning rates every update: the held ones skip their steps instead.
        for optimizer in (mopo.actor.optimizer, mopo.ent_coef_optimizer):
            optimizer.step = lambda *args, **kwargs: None  # type: ignore[method-assign]
    with tempfile.TemporaryDirectory() as log_dir:
        mopo.set_logger(configure(log_dir, ["csv"]))
        mopo.learn(updates * kwargs["rollout_batch_size"])
    model.critic.load_state_dict(mopo.critic.state_dict())
    model.critic_target.load_state_dict(mopo.critic_target.state_dict())
    if not hold_actor:
        model.actor.load_state_dict(mopo.actor.state_dict())
        with th.no_grad():
            model.log_ent_coef.copy_(mopo.log_ent_coef)


def modify(model: SAC, modifier: str, seed: int, cell: Cell, data_dir: str | None) -> None:
    """Apply one ``@`` modifier to the offline SAC in place."""
    if modifier.startswith(("mopo_critic", "mopo_sac")):
        if data_dir is None:
            raise ValueError(f"{modifier} rolls out MOPO's model env from the dataset: pass --data-dir")
        prefix = "mopo_critic" if modifier.startswith("mopo_critic") else "mopo_sac"
        refit_with_mopo(model, cell, seed, int(modifier[len(prefix) :]), data_dir, hold_actor=prefix == "mopo_critic")
    elif modifier.startswith("alpha"):
        assert model.log_ent_coef is not None, "alpha<x> sets a tuned temperature: the start has a fixed one"
        with th.no_grad():
            model.log_ent_coef.fill_(float(th.log(th.tensor(float(modifier[len("alpha") :])))))
    elif modifier == "fresh_critic":
        th.manual_seed(seed)
        fresh = type(model.policy)(model.observation_space, model.action_space, model.lr_schedule, **model.policy_kwargs)
        model.critic.load_state_dict(fresh.critic.state_dict())
        model.critic_target.load_state_dict(fresh.critic.state_dict())
    else:
        raise ValueError(f"Unknown modifier {modifier!r}: alpha<x>, fresh_critic, held_alpha, mopo_critic<n> or mopo_sac<n>")


def prepared_start(cell: Cell, seed: int, start: str, data_dir: str | None) -> tuple[SAC, bool]:
    """
    The offline SAC ``start`` names with its model modifiers applied, and whether it names ``@held_alpha`` (a
    modifier of the online learner, :func:`swap_learner`'s).
    """
    name, *modifiers = start.split("@")
    model = load_start(cell, seed, name)
    for modifier in modifiers:
        if modifier != "held_alpha":
            modify(model, modifier, seed, cell, data_dir)
    return model, "held_alpha" in modifiers


def add_swap_arguments(parser: argparse.ArgumentParser, timesteps: int, eval_freq: int) -> None:
    """The cell's arguments and ``--task``, ``--starts``, ``--timesteps``, ``--eval-freq`` and ``--data-dir``."""
    add_cell_arguments(parser)
    parser.add_argument("--task", choices=("same", "novel"), default="novel")
    parser.add_argument("--starts", nargs="+", required=True)
    parser.add_argument("--timesteps", type=int, default=timesteps, help="real steps of each fine-tuning run")
    parser.add_argument("--eval-freq", type=int, default=eval_freq)
    parser.add_argument("--data-dir", help="folder of the ready datasets (mopo_critic<n> and mopo_sac<n> only)")


def swap_learner(model: SAC, cell: Cell, seed: int, task: str, held_alpha: bool = False) -> SAC:
    """
    MOPO + MBPO's online learner (``MBPO.from_offline``) started from ``model`` on ``task``'s env, with the cell's
    ensemble of ``seed`` and the job's settings.

    :param held_alpha: keep the start's temperature through the run (the learner's entropy target then plays no part).
    """
    job = Job("online", "mopo_mbpo", cell.env_id, cell.kind, seed, task)
    ensemble = ProbabilisticEnsemble.load(cell.layout.ensemble_path(cell.env_id, cell.kind, seed), device="cpu")
    learner = make_online_learner(
        "mopo_mbpo", Monitor(gym.make(cell.task_env_id(task))), cell.env_id, online_learner_kwargs(job, cell.layout.preset),
        offline=(model, ensemble), seed=seed, device="cpu",
    )  # fmt: skip
    if held_alpha:
        assert learner.log_ent_coef is not None, "held_alpha holds a tuned temperature: the learner has a fixed one"
        # SB3's SAC tunes its temperature only while it has an optimizer for it, and otherwise reads ent_coef_tensor.
        learner.ent_coef_tensor = th.exp(learner.log_ent_coef.detach()).clone()
        learner.ent_coef_optimizer = None
    return learner


def fine_tune(
    model: SAC,
    cell: Cell,
    seed: int,
    task: str,
    timesteps: int,
    eval_freq: int,
    episodes: int,
    held_alpha: bool = False,
) -> list[dict[str, Any]]:
    """
    ``model`` fine-tuned by :func:`swap_learner` for ``timesteps`` real steps; its evaluation records
    (``online_steps``, ``normalized_score``, ...), every ``eval_freq`` steps over ``episodes`` deterministic episodes.
    """
    learner = swap_learner(model, cell, seed, task, held_alpha)
    task_env = cell.task_env_id(task)
    with tempfile.TemporaryDirectory() as log_dir:
        return learn_online(learner, task_env, cell.env_id, timesteps, eval_freq, episodes, log_dir, seed=seed)


def resumed_runs(
    out: str, seeds: Sequence[int], starts: Sequence[str], run: Callable[[int, str], list[dict[str, Any]]]
) -> list[dict[str, Any]]:
    """
    The rows of ``run(seed, start)`` for every seed and start, kept in the csv next to ``out``: pairs already there
    are not run again, and the csv is rewritten after each run, so a stopped script resumes where it stopped.
    """
    csv_path = os.path.splitext(out)[0] + ".csv"
    rows = pd.read_csv(csv_path).to_dict("records") if os.path.exists(csv_path) else []
    done = {(row["start"], row["seed"]) for row in rows}
    for seed in seeds:
        for start in starts:
            if (start, seed) not in done:
                rows.extend(run(seed, start))
                pd.DataFrame(rows).to_csv(csv_path, index=False)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_swap_arguments(parser, timesteps=10000, eval_freq=1000)
    parser.add_argument("--episodes", type=int, default=5, help="deterministic episodes per evaluation")
    args = parser.parse_args()
    th.set_num_threads(1)
    cell = parse_cell(args)

    def run(seed: int, start: str) -> list[dict[str, Any]]:
        model, held_alpha = prepared_start(cell, seed, start, args.data_dir)
        records = fine_tune(model, cell, seed, args.task, args.timesteps, args.eval_freq, args.episodes, held_alpha=held_alpha)
        return [{"start": start, "seed": seed, "online_steps": record["online_steps"],
                 "normalized_score": record["normalized_score"]} for record in records]  # fmt: skip

    rows = resumed_runs(args.out, args.seeds, args.starts, run)
    table = pd.DataFrame(rows).pivot_table(index="start", columns="online_steps", values="normalized_score", aggfunc="mean")
    seeds = pd.DataFrame(rows).groupby("start")["seed"].nunique()
    title = f"Offline starts fine-tuned by MOPO + MBPO's online learner ({args.preset}, {args.cell}, {args.task} task)"
    lines = [*markdown_head(title, __doc__), "", "Mean normalized score over the seeds at each real step:", ""]
    lines.append("| start | seeds | " + " | ".join(str(int(step)) for step in table.columns) + " |")
    lines.append("|---|---|" + "---|" * len(table.columns))
    for start in args.starts:
        if start in table.index:
            values = " | ".join(f"{value:.1f}" for value in table.loc[start])
            lines.append(f"| {start} | {seeds[start]} | {values} |")
    write_table(lines, args.out, append=False)


if __name__ == "__main__":
    main()
