"""
Where HiP3's score goes in the first online steps: a benchmark HiP3 job's online stage rerun from its offline
artifacts (the pool is built, as the benchmark's own online job would, where the results root lacks it), evaluating
the bandit's policy (what the benchmark scores) and every arm alone at fixed learner steps, for several variants of
the online stage.

The benchmark's `switch.csv` shows the bandit's policy losing most of its step-0 score within 100 steps. Several causes
can do that, and the variants take them apart:

- ``default``: the benchmark's online stage as it is (SAC on the reward, Alg. 1 line 27).
- ``frozen``: no gradient update at all (the bandit still learns and picks per state): what the per-state switching
  between arms costs with the arms as the pool left them.
- ``k1``: one arm (the top-K's best), so the bandit has nothing to switch between and the arm gets every update.
- ``alpha<x>``: every arm starts its online temperature at ``x`` (reward units) instead of its offline alpha.
- ``bandit_lr1``: LinUCB's learning rate 1 instead of 0.1 (the bandit commits faster).
- ``bandit=<name>``: another bandit of ``sb3_hip3.common.bandits`` (``ucb``, ``best``, ...) at its defaults.
- ``critic_frozen``: every arm's critic (and target) kept at its offline weights: the actor climbs the offline Q_r.
- ``actor_warmup<n>``: every arm's actor kept at its offline weights for the first n learner steps (critic trains).
- ``pessimistic_actor_only``: the actor alone climbs ``Q_r + c Q_u`` of both frozen offline critics, c putting
  ``Q_u`` in its reference vector's share (``v_u / (hi_u - lo_u)`` against ``v_r / (hi_r - lo_r)``).
- ``tradeoff``: HiP3's ``online_objective="tradeoff"``: each arm climbs ``Q_r + w Q_u`` on ``r + w u_hat`` online.
- ``tradeoff_start``: HiP3's ``online_objective="tradeoff_start"``: each arm's critic starts as ``Q_r + w Q_u`` and
  learns the reward alone (its pessimism fades through the bootstrap, as MOPO's penalty does under MBPO).
- ``keep_adam``: ``default``, the arms keeping their offline Adam moments (the learner clears them).
- ``real_ratio<x>``: x of every batch from real transitions (MBPO's 0.05 in every preset).
- ``anchor<b>[@<n>]``: HiP3's ``anchor_coef=b`` (and ``anchor_steps=n``): after each update the trained arm's actor
  moves the fraction b of the way back to its pool policy.
- ``bc<beta>[@<n>]``: HiP3's ``behaviour_anchor=beta`` (and ``anchor_steps=n``): every arm's actor climbs
  ``Q - beta mean|Q| |a - mu_0(s)|^2``, mu_0 its pool policy (TD3+BC's regularizer; TD3+BC's own weight is 0.4).
- ``lr<x>``: learning rate x for every online network (Table 6: 3e-4).
- ``critic_pretrain<n>``: before the first real step, every arm's critics take n SAC updates on real transitions
  alone (D_E: the top-K rollouts, which include the falls of the pool's other policies), the actor and temperature
  held: the offline critics calibrated on real data before the actor climbs them.
- ``brake<c>``: HiP3's ``uncertainty_brake=c``: every arm's actor climbs ``Q + c u_hat`` of the online model (u_hat
  one step, through the model; the critic unchanged).
- ``topk_horizon<h>``: the top-K selection's real rollouts cut at h steps (mini: 100; ``bench_topk.py``).
- ``conservative<c>[@<n>]``: HiP3's ``conservative_coef=c`` (and ``anchor_steps=n``): CQL(H)'s penalty on every
  arm's critic, each critic update also lowering ``log mean exp Q(s, a)`` over uniform and current-policy actions
  (importance-weighted) and raising ``Q`` at the batch's own actions: whether the actor's run to the action corners
  is the critic extrapolating to actions no batch holds.
- ``keep_pool``: HiP3's ``keep_pool_policies`` (with ``warm``, which it needs): each top-K policy also kept as the
  pool left it, never trained and acting deterministically, beside its fine-tuned copy (PEX's policy expansion);
  the copies act and train, and the bandit's policy (row ``bandit``) is deployed as kept until a copy's episodes
  earn more.
- ``horizon<h>``: HiP3's ``bandit_horizon=h``: the bandit chooses every h real steps (and at each episode's start),
  its choice acts for those steps and is rewarded with their discounted return (1: a choice per step, Alg. 1).
- ``warm``: HiP3's ``warm_start_bandit``: the bandit's first observations are the top-K selection's real rollouts,
  cut into the choices it would hold, credited to each policy's arm (the kept one with ``keep_pool``).
- ``<a>+<b>``: both variants at once (their hooks run in order).

Columns: ``policy`` is ``bandit`` or ``arm<k>``; ``alpha`` the arm's temperature at that step (the bandit row: mean);
``length`` the mean episode length; ``saturated`` the share of action components with |a| > 0.95 in those episodes,
``mean_abs_action`` their mean |a| (the action box is [-1, 1]).

    python benchmarks/bench_switch.py --results <benchmark results root> --data-dir ../shared/datasets \\
        --cell hopper-random --seeds 0 --tasks same --variants frozen k1 alpha0.05 alpha1e-06 critic_frozen \\
        actor_warmup500 lr3e-5 pessimistic_actor_only tradeoff keep_adam real_ratio0.5 --out benchmarks/results/switch
    python benchmarks/bench_switch.py ... --seeds 0 1 2 --variants default anchor0.5 --out benchmarks/results/switch
"""

import argparse
import copy
import os
import shlex
import sys
import time
import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pandas as pd
import torch as th
from bench_critic_ascent import write_table
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_hip3.benchmark import ABLATIONS, FAMILY_ENV_IDS, Job, Layout, build_hip3, results_folder
from sb3_hip3.common.evaluation import evaluation_seed
from sb3_hip3.common.io import atomic_path
from sb3_hip3.common.scores import normalized_score
from sb3_hip3.data import load_dataset
from sb3_hip3.envs import novel_env_id
from sb3_hip3.hip3 import HiP3

#: A per-step hook on the online learner (called before each real step's update), or None.
Hook = Callable[[Any], None] | None


class ArmProbe(BaseCallback):
    """At the given learner steps: ``n_episodes`` deterministic episodes of the bandit's policy and of each arm."""

    def __init__(
        self, hip3: HiP3, env_id: str, task_env: str, steps: list[int], n_episodes: int, seed: int, hook: Hook = None
    ) -> None:
        super().__init__()
        self.hip3, self.env_id, self.steps, self.n_episodes, self.seed = hip3, env_id, set(steps), n_episodes, seed
        self.hook = hook
        self.eval_env = Monitor(gym.make(task_env))
        self.rows: list[dict[str, Any]] = []

    def _score(self, predictor: Any) -> tuple[float, float, float, float]:
        """Mean return, mean episode length, the share of action components at the bounds (|a| > 0.95), mean |a|."""
        actions: list[np.ndarray] = []

        class Recorder:
            def predict(self, *args: Any, **kwargs: Any) -> Any:
                action, state = predictor.predict(*args, **kwargs)
                actions.append(np.asarray(action))
                return action, state

        self.eval_env.reset(seed=self.seed)
        returns, lengths = evaluate_policy(
            Recorder(), self.eval_env, self.n_episodes, deterministic=True, return_episode_rewards=True
        )
        magnitudes = np.abs(np.concatenate(actions))
        return float(np.mean(returns)), float(np.mean(lengths)), float(np.mean(magnitudes > 0.95)), float(magnitudes.mean())

    def _probe(self) -> None:
        learner = self.model
        alphas = [float(th.exp(arm.log_ent_coef.detach()).item()) for arm in learner.arms]
        predictors: list[tuple[str, Any, float]] = [("bandit", self.hip3, float(np.mean(alphas)))]
        # A frozen pool policy (keep_pool) scores what its copy scored at step 0: not probed again.
        predictors += [(f"arm{k}", arm.policy, alphas[k]) for k, arm in enumerate(learner.arms) if arm.copy_of is None]
        for name, predictor, alpha in predictors:
            ret, length, saturated, magnitude = self._score(predictor)
            self.rows.append({
                "learner_steps": learner.num_timesteps, "policy": name, "return": ret, "length": length,
                "saturated": saturated, "mean_abs_action": magnitude,
                "normalized_score": float(normalized_score(self.env_id, ret)), "alpha": alpha,
                "updates": int(learner.arm_updates.sum()) if name == "bandit" else int(learner.arm_updates[int(name[3:])]),
            })  # fmt: skip

    def _on_training_start(self) -> None:
        if self.hook is not None:
            self.hook(self.model)
        self._probe()

    def _on_step(self) -> bool:
        # Called inside the step's collect_rollouts: after the previous update, before this step's.
        if self.hook is not None:
            self.hook(self.model)
        if self.model.num_timesteps in self.steps:
            self._probe()
        # Nothing is probed past the last step: stop there rather than spend the rest of the budget.
        return self.model.num_timesteps < max(self.steps)


class _Restore:
    """Puts the named networks of every arm back to their state at the switch, for the first ``steps`` learner steps."""

    def __init__(self, networks: tuple[str, ...], steps: int | None) -> None:
        self.networks, self.steps = networks, steps
        self.saved: list[dict[str, Any]] | None = None

    def __call__(self, learner: Any) -> None:
        if self.saved is None:
            self.saved = [
                {name: copy.deepcopy(getattr(arm.policy, name).state_dict()) for name in self.networks} for arm in learner.arms
            ]
        if self.steps is not None and learner.num_timesteps > self.steps:
            return
        for arm, saved in zip(learner.arms, self.saved):
            for name, state in saved.items():
                getattr(arm.policy, name).load_state_dict(state)


def _pessimistic_actor_only(hip3: HiP3) -> Hook:
    """Replace the online update by actor steps on the offline trade-off, both offline critics frozen."""

    def train(learner: Any, gradient_steps: int, batch_size: int) -> None:
        arm, model = learner.arms[learner.active_arm], hip3.arm_models[learner.active_arm]
        scale, (v_r, v_u) = model.current_objective_scale(), model.reference_vector
        utility_weight = (v_u / scale.utility_span) / (v_r / scale.reward_span)
        policy = arm.policy
        alpha = float(th.exp(arm.log_ent_coef.detach()).item())
        for _ in range(gradient_steps):
            observations = learner.replay_buffer.sample(batch_size).observations
            actions, log_prob = policy.actor.action_log_prob(observations)
            q_r = th.min(th.cat(policy.critic(observations, actions), dim=1), dim=1)[0]
            q_u = th.min(th.cat(policy.critic_u(observations, actions), dim=1), dim=1)[0]
            loss = (alpha * log_prob - q_r - utility_weight * q_u).mean()
            policy.actor.optimizer.zero_grad()
            loss.backward()
            policy.actor.optimizer.step()

    def hook(learner: Any) -> None:
        learner.train = lambda gradient_steps, batch_size: train(learner, gradient_steps, batch_size)

    return hook


def _once(setup: Callable[[Any], None]) -> Hook:
    """A hook that runs ``setup(learner)`` at its first call only (before the first step)."""
    done = False

    def hook(learner: Any) -> None:
        nonlocal done
        if not done:
            done = True
            setup(learner)

    return hook


def _keep_adam(hip3: HiP3) -> Hook:
    """Arms keep their offline Adam moments (HierarchicalSAC clears them): the moments are restored at the first step."""

    def restore(learner: Any) -> None:
        for arm, model in zip(learner.arms, hip3.pool_models_at_switch):
            for name in ("actor", "critic"):
                getattr(arm.policy, name).optimizer.load_state_dict(model[name])

    return _once(restore)


def _snapshot_adam(hip3: HiP3) -> Hook:
    original = hip3._select_online_policies

    def select(venv: Any) -> Any:
        models, steps, transitions, rollouts = original(venv)
        hip3.pool_models_at_switch = [
            {name: copy.deepcopy(getattr(model.policy, name).optimizer.state_dict()) for name in ("actor", "critic")}
            for model in models
        ]
        return models, steps, transitions, rollouts

    hip3._select_online_policies = select  # type: ignore[method-assign]
    return _keep_adam(hip3)


def _critic_pretrain(updates: int) -> Hook:
    """Every trained arm's critic takes ``updates`` SAC steps on real batches before the first step, actor and alpha held."""

    def pretrain(learner: Any) -> None:
        buffer, active = learner.replay_buffer, learner.active_arm
        real_ratio, buffer.real_ratio = buffer.real_ratio, 1.0
        for k, arm in enumerate(learner.arms):
            if arm.copy_of is not None:  # a kept pool policy (keep_pool) never trains
                continue
            learner.select_arm(k)
            held = (arm.policy.actor.optimizer, arm.ent_coef_optimizer)
            for optimizer in held:
                optimizer.step = lambda *args, **kwargs: None
            learner.train(gradient_steps=updates, batch_size=learner.batch_size)
            for optimizer in held:
                del optimizer.step
                optimizer.zero_grad()
        buffer.real_ratio = real_ratio
        learner.select_arm(active)

    return _once(pretrain)


def _decaying(key: str, text: str) -> Callable[[HiP3], Hook]:
    """``<weight>[@<steps>]``: HiP3's ``key`` at that weight, falling to 0 over ``steps`` real steps (none: constant)."""
    coef, _, steps = text.partition("@")

    def set_weight(hip3: HiP3) -> Hook:
        setattr(hip3, key, float(coef))
        hip3.anchor_steps = int(steps) if steps else None
        return None

    return set_weight


def _other_bandit(name: str) -> Callable[[HiP3], Hook]:
    """HiP3's bandit replaced by ``name`` at its own defaults."""

    def use_bandit(hip3: HiP3) -> Hook:
        hip3.bandit_name, hip3.bandit_kwargs = name, {}
        return None

    return use_bandit


#: Variants that set one HiP3 attribute from the number after their prefix: prefix -> (attribute, parser).
NUMERIC_VARIANTS: dict[str, tuple[str, Callable[[str], Any]]] = {
    "alpha": ("ent_coef", lambda text: f"auto_{float(text):g}"),
    "real_ratio": ("real_ratio", float),
    "topk_horizon": ("topk_horizon", int),
    "brake": ("uncertainty_brake", float),
    "lr": ("learning_rate", float),
    "horizon": ("bandit_horizon", int),
}


def _variant(name: str) -> Callable[[HiP3], Hook]:
    """The change a variant makes to the HiP3 object before fine-tuning, returning its per-step hook."""
    if "+" in name:
        parts = [_variant(part) for part in name.split("+")]

        def combined(hip3: HiP3) -> Hook:
            hooks = [hook for hook in (part(hip3) for part in parts) if hook is not None]

            def run_all(learner: Any) -> None:
                for hook in hooks:
                    hook(learner)

            return run_all if hooks else None

        return combined

    def setting(key: str, value: Any) -> Callable[[HiP3], Hook]:
        return lambda hip3: setattr(hip3, key, value)

    for prefix, (key, parse) in NUMERIC_VARIANTS.items():
        if name.startswith(prefix):
            return setting(key, parse(name[len(prefix) :]))
    if name.startswith("bandit="):
        return _other_bandit(name[len("bandit=") :])
    if name.startswith("critic_pretrain"):
        updates = int(name[len("critic_pretrain") :])
        return lambda hip3: _critic_pretrain(updates)
    for prefix, key in (("anchor", "anchor_coef"), ("bc", "behaviour_anchor"), ("conservative", "conservative_coef")):
        if name.startswith(prefix) and name[len(prefix) : len(prefix) + 1].isdigit():
            return _decaying(key, name[len(prefix) :])
    if name.startswith("actor_warmup"):
        steps = int(name[len("actor_warmup") :])
        return lambda hip3: _Restore(("actor",), steps)
    variants: dict[str, Callable[[HiP3], Hook]] = {
        "default": lambda hip3: None,
        "frozen": setting("gradient_steps", 0),
        "k1": setting("n_online_policies", 1),
        "bandit_lr1": lambda hip3: hip3.bandit_kwargs.update(learning_rate=1.0),
        "critic_frozen": lambda hip3: _Restore(("critic", "critic_target"), None),
        "pessimistic_actor_only": _pessimistic_actor_only,
        "tradeoff": setting("online_objective", "tradeoff"),
        "tradeoff_start": setting("online_objective", "tradeoff_start"),
        "keep_adam": _snapshot_adam,
        "keep_pool": setting("keep_pool_policies", True),
        "warm": setting("warm_start_bandit", True),
    }
    if name not in variants:
        raise ValueError(
            f"Unknown variant {name!r}: {sorted(variants)}, alpha<x>, lr<x>, real_ratio<x>, anchor<b>, actor_warmup<n>, "
            "critic_pretrain<n>, topk_horizon<h>, brake<c>, bc<beta>, conservative<c>, horizon<h>, bandit=<name>, <a>+<b>"
        )
    return variants[name]


def run(
    results: str,
    data_dir: str | None,
    preset: str,
    cell: str,
    seed: int,
    task: str,
    variant: str,
    steps: list[int],
    episodes: int,
    ablation: tuple[str, str] | None = None,
) -> list[dict[str, Any]]:
    """
    One probed online stage.

    :param ablation: ``(ablation, variant)``: the job of that variant of the ablation's results folder instead of the
        grid's HiP3 (its pool built with the variant's overrides).
    """
    family, kind = cell.split("-", 1)
    env_id = FAMILY_ENV_IDS[family]
    if ablation is None:
        layout = Layout(os.path.join(results, preset), data_dir, preset)
        job = Job("online", "hip3", env_id, kind, seed, task)
    else:
        name, variant_name = ablation
        layout = Layout(results_folder(results, preset, name), data_dir, preset)
        overrides = tuple(sorted(ABLATIONS[name][variant_name].items()))
        job = Job("online", "hip3", env_id, kind, seed, task, variant_name, overrides)
    hip3 = build_hip3(job, layout, preset)
    hip3.learn_offline(load_dataset(layout.dataset_path(env_id, kind), env_id=env_id))
    hook = _variant(variant)(hip3)
    task_env = env_id if task == "same" else novel_env_id(env_id)
    probe = ArmProbe(hip3, env_id, task_env, steps, episodes, evaluation_seed(seed) or 0, hook)
    start = time.perf_counter()
    # The top-K rollouts' steps come out of the budget: at most one full rollout per pool policy.
    total = len(hip3.pool) * hip3.topk_rollouts * hip3.topk_horizon + max(steps) + 1
    hip3.finetune(
        task_env, total, callback=probe, log_dir=os.path.join(layout.root, "switch-probe", f"{cell}-{seed}-{task}-{variant}")
    )
    wall = time.perf_counter() - start
    return [{"variant": variant, "task": task, "seed": seed, **row, "wall_s": wall} for row in probe.rows]


def _markdown(rows: pd.DataFrame, column: str, digits: int = 1) -> list[str]:
    """Mean of ``column`` over seeds, one row per (variant, task, policy), one column per learner step."""
    keys = ["variant", "task", "policy"]
    summary = rows.pivot_table(index=keys, columns="learner_steps", values=column, aggfunc="mean")
    seeds = rows.groupby(keys)["seed"].nunique()
    steps = [str(step) for step in summary.columns]
    lines = ["| variant | task | policy | seeds | " + " | ".join(steps) + " |", "|---|---|---|---|" + "---|" * len(steps)]
    for (variant, task, policy), row in summary.iterrows():
        values = " | ".join("-" if np.isnan(value) else f"{value:.{digits}f}" for value in row)
        lines.append(f"| {variant} | {task} | {policy} | {seeds[(variant, task, policy)]} | {values} |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", required=True, help="a benchmark results root holding the cell's artifacts")
    parser.add_argument("--data-dir", default=None, help="the benchmark's --data-dir (ready datasets)")
    parser.add_argument("--preset", default="mini")
    parser.add_argument("--cell", default="hopper-random")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--tasks", nargs="+", default=["same", "novel"])
    parser.add_argument("--variants", nargs="+", default=["default", "frozen", "k1"])
    parser.add_argument("--steps", type=int, nargs="+", default=[0, 50, 100, 250, 500, 1000])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--out", default=None, help="folder for switch.csv (appended, resumable) and switch.md")
    parser.add_argument(
        "--ablation", nargs=2, default=None, metavar=("NAME", "VARIANT"), help="probe an ablation variant's HiP3 job"
    )
    args = parser.parse_args()
    if args.ablation is not None and args.ablation[1] not in ABLATIONS.get(args.ablation[0], {}):
        parser.error(f"--ablation: no variant {args.ablation[1]!r} of {args.ablation[0]!r}")
    th.set_num_threads(1)
    warnings.filterwarnings("ignore", message="Mean of empty slice")
    warnings.filterwarnings("ignore", message="invalid value encountered")
    csv_path = None if args.out is None else os.path.join(args.out, f"{args.cell}.csv")
    table = pd.read_csv(csv_path) if csv_path and os.path.exists(csv_path) else pd.DataFrame()
    for seed in args.seeds:
        for task in args.tasks:
            for variant in args.variants:
                if len(table) and ((table.seed == seed) & (table.task == task) & (table.variant == variant)).any():
                    continue
                rows = run(
                    args.results, args.data_dir, args.preset, args.cell, seed, task, variant, args.steps, args.episodes,
                    None if args.ablation is None else tuple(args.ablation),
                )  # fmt: skip
                table = pd.concat([table, pd.DataFrame(rows)], ignore_index=True)
                print(pd.DataFrame(rows).to_string(index=False), flush=True)
                if csv_path is not None:
                    os.makedirs(args.out, exist_ok=True)
                    with atomic_path(csv_path) as tmp:
                        table.to_csv(tmp, index=False)
    if args.out is None:
        return
    lines = [
        f"# The first online steps of HiP3, per arm ({args.preset}, {args.cell})",
        "",
        *__doc__.strip().splitlines()[:-5],
        f"`{shlex.join(['python', *sys.argv])}`",
    ]
    captions = {
        "normalized_score": "Mean normalized score",
        "length": "Mean episode length",
        "mean_abs_action": "Mean |action| (the action box is [-1, 1])",
    }
    for column, caption in captions.items():
        rows = table.dropna(subset=[column]) if column in table else table.iloc[:0]
        if rows.empty:
            continue
        lines += ["", f"{caption} over the seeds run ({args.episodes} episodes each) at each learner step:", ""]
        lines += _markdown(rows, column, digits=2 if column == "mean_abs_action" else 1)
    write_table(lines, os.path.join(args.out, f"{args.cell}.md"), append=False)


if __name__ == "__main__":
    main()
