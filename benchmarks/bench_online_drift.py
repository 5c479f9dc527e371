"""
Where the first online updates move an offline start: its actor and critic under MOPO + MBPO's online learner.

``bench_online_swap.py`` shows MOPO's start climbing under MOPO + MBPO's online learner while HiP3's pool policies,
with their own critic, a fresh one or one re-fit MOPO's way, fall within the first 1,000 real steps. This probe runs
the same learner (``MBPO.from_offline``, the benchmark's settings, the job's seed) from a start (the swap's syntax:
``mopo``, ``hip3:<pool policy>``, ``@`` modifiers) and, at each of ``--steps`` real steps, measures on two fixed sets
of states, the dataset's (``data``, 2,000 drawn once) and those the start itself visits on the task (``task``, its
deterministic episodes before any update):

- ``action change``: the RMS over states and action dimensions of ``a_t(s) - a_0(s)``, the deterministic actions
  now and at the switch (actions in [-1, 1]);
- ``saturated``: the fraction of deterministic action components with ``|a| > 0.99`` (tanh's flat ends, where the
  actor's gradient vanishes);
- ``log std``: the actor's mean pre-tanh log standard deviation;
- ``Q``: the learner's critic (min of the twins, reward units) at ``(s, a_t(s))``;
- ``Q gain``: ``Q_t(s, a_t(s)) - Q_t(s, a_0(s))``, how much the current critic prefers where the actor went over where
  it started;
- ``|dQ/da|``: the RMS norm of the critic's action gradient at ``(s, a_t(s))``, how hard the critic pulls the actor.

A start whose actor moves far on the task's states while its critic's gain stays small is pulled by a critic that does
not know those states; one that barely moves, by one that does.

    python benchmarks/bench_online_drift.py --results benchmarks/results --preset midi --cell hopper-medium-replay \\
        --seeds 0 --task novel --starts mopo hip3:ref2-plus-0 --steps 0 100 250 500 1000 \\
        --data-dir ../shared/datasets --out benchmarks/results/online_drift-midi-medium-replay.md
"""

import argparse
import tempfile

import numpy as np
import pandas as pd
import torch as th
from bench_critic_ascent import write_table
from bench_online_swap import prepared_start, resumed_runs, swap_learner
from pool_artifacts import Cell, add_cell_arguments, episode_states, markdown_head, parse_cell
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure

from sb3_hip3.benchmark import Layout
from sb3_hip3.common.evaluation import evaluation_seed
from sb3_hip3.data import load_dataset

METRICS = ("action_change", "saturated", "log_std", "q", "q_gain", "q_action_gradient")


def deterministic_actions(model: SAC, states: th.Tensor) -> th.Tensor:
    """The actor's deterministic actions on ``states`` (n, obs_dim), in the policy's [-1, 1] box, (n, action_dim)."""
    with th.no_grad():
        return model.actor(states, deterministic=True)


def drift(model: SAC, states: th.Tensor, start_actions: th.Tensor) -> dict[str, float]:
    """The probe's measures (see the module docstring) of ``model`` on ``states`` against the switch's actions."""
    actions = deterministic_actions(model, states)
    with th.no_grad():
        _, log_std, _ = model.actor.get_action_dist_params(states)
        q_now = th.min(th.cat(model.critic(states, actions), dim=1), dim=1)[0]
        q_start = th.min(th.cat(model.critic(states, start_actions), dim=1), dim=1)[0]
    probe = actions.clone().requires_grad_(True)
    q_probe = th.min(th.cat(model.critic(states, probe), dim=1), dim=1)[0]
    (gradient,) = th.autograd.grad(q_probe.sum(), probe)
    return {
        "action_change": float((actions - start_actions).pow(2).mean().sqrt()),
        "saturated": float((actions.abs() > 0.99).float().mean()),
        "log_std": float(log_std.mean()),
        "q": float(q_now.mean()),
        "q_gain": float((q_now - q_start).mean()),
        "q_action_gradient": float(gradient.pow(2).sum(dim=1).mean().sqrt()),
    }


class DriftProbe(BaseCallback):
    """Records :func:`drift` on each named state set at the learner's real steps in ``steps``."""

    def __init__(self, state_sets: dict[str, th.Tensor], steps: list[int]) -> None:
        super().__init__()
        self.state_sets = state_sets
        self.steps = set(steps)
        self.start_actions: dict[str, th.Tensor] = {}
        self.records: list[dict[str, float | int | str]] = []

    def probe(self, model: SAC, step: int) -> None:
        """Measure ``model`` now, as real step ``step``; the first call fixes the switch's actions."""
        for name, states in self.state_sets.items():
            if name not in self.start_actions:
                self.start_actions[name] = deterministic_actions(model, states)
            self.records.append({"states": name, "online_steps": step, **drift(model, states, self.start_actions[name])})

    def _on_step(self) -> bool:
        if self.num_timesteps in self.steps:
            assert isinstance(self.model, SAC)
            self.probe(self.model, self.num_timesteps)
        return True


def probe_start(cell: Cell, seed: int, start: str, args: argparse.Namespace) -> list[dict[str, float | int | str]]:
    """The probe's records of ``start`` fine-tuned by MOPO + MBPO's online learner up to the last of ``args.steps``."""
    model, held_alpha = prepared_start(cell, seed, start, args.data_dir)
    layout = Layout(cell.layout.root, args.data_dir, cell.layout.preset)
    dataset = load_dataset(layout.dataset_path(cell.env_id, cell.kind), env_id=cell.env_id)
    rows = np.random.default_rng(seed).choice(len(dataset.observations), size=args.data_states, replace=False)
    # The start's own deterministic episodes on the task, from the evaluation's seeds.
    seeds = [evaluation_seed(seed) + episode for episode in range(args.episodes)]
    task = episode_states(model, cell.task_env_id(args.task), seeds, deterministic=True)
    state_sets = {
        "data": th.as_tensor(dataset.observations[rows], dtype=th.float32),
        "task": th.as_tensor(task, dtype=th.float32),
    }
    learner = swap_learner(model, cell, seed, args.task, held_alpha)
    probe = DriftProbe(state_sets, args.steps)
    if 0 in args.steps:
        probe.probe(learner, 0)
    with tempfile.TemporaryDirectory() as log_dir:
        learner.set_logger(configure(log_dir, ["csv"]))
        learner.learn(max(args.steps), callback=probe)
    return [{"start": start, "seed": seed, **record} for record in probe.records]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_cell_arguments(parser)
    parser.add_argument("--task", default="novel", choices=["same", "novel"])
    parser.add_argument("--starts", nargs="+", required=True, help="offline starts, as bench_online_swap.py names them")
    parser.add_argument("--steps", type=int, nargs="+", default=[0, 100, 250, 500, 1000], help="real steps to probe at")
    parser.add_argument("--data-dir", required=True, help="folder of the ready datasets")
    parser.add_argument("--data-states", type=int, default=2000, help="dataset states drawn for the data set")
    parser.add_argument("--episodes", type=int, default=2, help="deterministic episodes of the start for the task set")
    args = parser.parse_args()
    th.set_num_threads(1)
    cell = parse_cell(args)
    rows = resumed_runs(args.out, args.seeds, args.starts, lambda seed, start: probe_start(cell, seed, start, args))
    frame = pd.DataFrame(rows)
    frame = frame[frame["start"].isin(args.starts) & frame["seed"].isin(args.seeds)]
    title = f"Where the first online updates move an offline start ({args.preset}, {args.cell}, {args.task} task)"
    lines = [*markdown_head(title, __doc__), ""]
    headers = ["action change", "saturated", "log std", "Q", "Q gain", "|dQ/da|"]
    for states in ("task", "data"):
        lines += [f"On the {states} states (one row per start, seed and real step):", ""]
        lines.append("| start | seed | real steps | " + " | ".join(headers) + " |")
        lines.append("|---|---|---|" + "---|" * len(headers))
        for _, row in frame[frame["states"] == states].iterrows():
            values = " | ".join(f"{row[metric]:.3f}" for metric in METRICS)
            lines.append(f"| {row['start']} | {row['seed']} | {row['online_steps']} | {values} |")
        lines.append("")
    write_table(lines[:-1], args.out, append=False)


if __name__ == "__main__":
    main()
