"""
What the first online updates do to a start's policy entropy and temperature, for the starts of
``bench_online_swap.py`` (``mopo``, ``hip3:<name>``, with its ``@`` modifiers, ``@held_alpha`` among them) under
MOPO + MBPO's online learner on the cell's task env.

At the switch: the policy's entropy (nats, SB3's squashed-Gaussian log-probability of a sampled action, negated)
on the states of 3 stochastic real episodes (seeded from 100) and on the last states of ``--horizon``-step model
rollouts from them (the kind of states the learner's batches hold), against the learner's target entropy. Then,
every ``--every`` actor updates of the fine-tuning run, the temperature and the entropy on those same real states,
and the deterministic evaluations every ``--eval-freq`` real steps (5 episodes), as ``bench_online_swap.py`` runs them.

    python benchmarks/bench_switch_entropy.py --results benchmarks/results --preset midi --cell hopper-medium-replay \\
        --seeds 0 --starts mopo hip3:ref2-plus-0 hip3:ref2-plus-0@held_alpha --timesteps 2500 \\
        --out benchmarks/results/switch_entropy-midi-medium-replay.md
"""

import argparse
import os
import tempfile
from typing import Any

import numpy as np
import pandas as pd
import torch as th
from bench_critic_ascent import write_table
from bench_online_swap import add_swap_arguments, prepared_start, swap_learner
from pool_artifacts import Cell, episode_states, markdown_head, parse_cell
from stable_baselines3 import SAC

import sb3_hip3.envs  # noqa: F401  (registers the novel ids)
from sb3_hip3.dynamics import ModelEnvVecEnv, ProbabilisticEnsemble
from sb3_hip3.recipes import learn_online


def entropy(model: SAC, states: np.ndarray) -> float:
    """Mean entropy estimate of ``model``'s policy on ``states`` (n, obs_dim): minus the log-probability of a sample."""
    with th.no_grad():
        _, log_prob = model.actor.action_log_prob(th.as_tensor(states, dtype=th.float32))
    return float(-log_prob.mean())


def switch_states(model: SAC, cell: Cell, seed: int, task: str, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """
    The states of 3 stochastic episodes of ``model`` on ``task``'s env, (n, obs_dim), and the states at the last
    step of ``horizon``-step rollouts of the cell's ensemble from each of them, acted by ``model``, (n, obs_dim) (a
    rollout the model ends early starts again from another of the real states).
    """
    real = episode_states(model, cell.task_env_id(task), [100, 101, 102], deterministic=False)
    ensemble = ProbabilisticEnsemble.load(cell.layout.ensemble_path(cell.env_id, cell.kind, seed), device="cpu")
    model_env = ModelEnvVecEnv(ensemble, real, env_id=cell.env_id, horizon=horizon, n_envs=len(real), seed=seed)
    obs = model_env.reset()
    for _ in range(horizon):
        action, _ = model.predict(obs, deterministic=False)
        obs, _, _, infos = model_env.step(action)
        # A rollout that ends is reset by the VecEnv: its last state is the terminal observation.
        last = np.array([info.get("terminal_observation", state) for info, state in zip(infos, obs)])
    return real, last


class EntropyTrace:
    """Every ``every`` steps of the learner's actor optimizer: (actor updates, temperature, entropy on ``states``)."""

    def __init__(self, learner: SAC, states: np.ndarray, every: int) -> None:
        self.learner, self.states, self.every = learner, states, every
        self.updates = 0
        self.rows: list[tuple[int, float, float]] = [(0, self.temperature(), entropy(learner, states))]
        learner.actor.optimizer.register_step_post_hook(self._after_step)

    def temperature(self) -> float:
        if self.learner.ent_coef_optimizer is None:
            return float(self.learner.ent_coef_tensor)
        assert self.learner.log_ent_coef is not None
        return float(th.exp(self.learner.log_ent_coef.detach()))

    def _after_step(self, *_: Any) -> None:
        self.updates += 1
        if self.updates % self.every == 0:
            self.rows.append((self.updates, self.temperature(), entropy(self.learner, self.states)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_swap_arguments(parser, timesteps=2500, eval_freq=500)
    parser.add_argument("--every", type=int, default=1000, help="actor updates between two entropy readings")
    parser.add_argument("--horizon", type=int, default=5, help="model steps of the rollouts the switch states start")
    args = parser.parse_args()
    th.set_num_threads(1)
    cell = parse_cell(args)
    at_switch, traces, scores = [], [], []
    for seed in args.seeds:
        for start in args.starts:
            model, held_alpha = prepared_start(cell, seed, start, args.data_dir)
            real, rolled = switch_states(model, cell, seed, args.task, args.horizon)
            learner = swap_learner(model, cell, seed, args.task, held_alpha=held_alpha)
            trace = EntropyTrace(learner, real, args.every)
            at_switch.append(
                (start, seed, trace.rows[0][1], learner.target_entropy, trace.rows[0][2], entropy(learner, rolled))
            )
            with tempfile.TemporaryDirectory() as log_dir:
                records = learn_online(
                    learner, cell.task_env_id(args.task), cell.env_id, args.timesteps, args.eval_freq, 5, log_dir, seed=seed
                )
            traces += [(start, seed, *row) for row in trace.rows]
            scores += [(start, seed, record["online_steps"], record["normalized_score"]) for record in records]
    title = f"Entropy and temperature through the first online updates ({args.preset}, {args.cell}, {args.task} task)"
    lines = [*markdown_head(title, __doc__), "", "At the switch:", ""]
    lines += [
        "| start | seed | temperature | target entropy | entropy, real states | entropy, model states |",
        "|---|---|---|---|---|---|",
    ]
    lines += [f"| {s} | {seed} | {a:.4f} | {t:.1f} | {r:.2f} | {m:.2f} |" for s, seed, a, t, r, m in at_switch]
    trace_table = pd.DataFrame(traces, columns=["start", "seed", "actor updates", "temperature", "entropy"])
    lines += ["", "Through the run (entropy on the switch's real states):", ""]
    lines += ["| start | seed | actor updates | temperature | entropy |", "|---|---|---|---|---|"]
    lines += [
        f"| {r.start} | {r.seed} | {r[2]} | {r.temperature:.4f} | {r.entropy:.2f} |"
        for r in trace_table.itertuples(index=False)
    ]
    score_table = pd.DataFrame(scores, columns=["start", "seed", "online_steps", "score"])
    pivot = score_table.pivot_table(index=["start", "seed"], columns="online_steps", values="score", sort=False)
    lines += ["", "Normalized score (5 deterministic episodes) at each real step:", ""]
    lines += ["| start | seed | " + " | ".join(str(int(step)) for step in pivot.columns) + " |"]
    lines += ["|---|---|" + "---|" * len(pivot.columns)]
    lines += [f"| {s} | {seed} | " + " | ".join(f"{v:.1f}" for v in row) + " |" for (s, seed), row in pivot.iterrows()]
    write_table(lines, args.out, append=False)
    trace_table.to_csv(os.path.splitext(args.out)[0] + ".csv", index=False)


if __name__ == "__main__":
    main()
