"""
Why HiP3's score drops in the first online steps: is it the pool policy's offline critic?

For the first policies of each pool, the real return (deterministic, seeded episodes) after k Adam steps (SAC's
learning rate, batch 256 of dataset states) that ascend one objective alone, with the offline critics held fixed:

- ``Q_r``: the model-reward critic, the only objective SAC keeps online (Alg. 1 line 27);
- ``Q_u``: the pessimism critic, which the offline actor also followed;
- ``entropy``: SAC's entropy bonus alone;
- ``random``: a random sign perturbation of every actor parameter by k x learning rate, the most that k Adam steps
  can move a parameter: how fragile the policy is to a change of that size in no particular direction.

    python benchmarks/bench_critic_ascent.py --env Hopper-v4 --dataset ../shared/datasets/hopper-random.npz \\
        --pool "pool (5 vectors)=<run_dir>/pool.zip" --out benchmarks/results/critic_ascent.md [--append]

A ``Q_r`` column that falls while ``random`` stays is a critic whose action gradient points away from real return.
``--mopo LABEL=PATH`` adds a MOPO policy for comparison: its single critic, trained on the penalized reward
r_hat - lambda u, stands in the ``Q_r`` column (it has no ``Q_u``).
"""

import argparse
import io
import os
import shlex
import sys

import gymnasium as gym
import numpy as np
import torch as th

from sb3_hip3.baselines import MOPO
from sb3_hip3.common.io import write_text_atomically
from sb3_hip3.data import load_dataset
from sb3_hip3.hip3.pool import ParetoPool
from sb3_hip3.mosaic import MOSAIC

OBJECTIVES = ("Q_r", "Q_u", "entropy", "random")


def real_return(model: MOSAIC | MOPO, env_id: str, n_episodes: int) -> float:
    """Mean undiscounted return of ``n_episodes`` deterministic episodes from the seeds 10000, 10001, ..."""
    env = gym.make(env_id)
    returns = []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=10_000 + episode)
        done, total = False, 0.0
        while not done:
            obs, reward, terminated, truncated, _ = env.step(model.predict(obs, deterministic=True)[0])
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


def ascend(
    model: MOSAIC | MOPO, objective: str, states: np.ndarray, checkpoints: list[int], env_id: str, n_episodes: int, seed: int
) -> list[float]:
    """The real return after each of ``checkpoints`` steps of ascent on ``objective`` (critics fixed)."""
    rng = np.random.default_rng(seed)
    actor, learning_rate = model.policy.actor, model.learning_rate
    assert isinstance(learning_rate, float)
    optimizer = th.optim.Adam(actor.parameters(), lr=learning_rate)
    # One random direction, walked k x learning rate far from the start at checkpoint k.
    start = [parameter.detach().clone() for parameter in actor.parameters()]
    signs = [th.as_tensor(rng.choice([-1.0, 1.0], size=tuple(p.shape)), dtype=p.dtype) for p in actor.parameters()]
    returns, done_steps = [], 0
    for step in checkpoints:
        if objective == "random":
            with th.no_grad():
                for parameter, origin, sign in zip(actor.parameters(), start, signs):
                    parameter.copy_(origin + step * learning_rate * sign)
        for _ in range(step - done_steps if objective != "random" else 0):
            obs = th.as_tensor(states[rng.integers(0, len(states), 256)])
            actions, log_prob = actor.action_log_prob(obs)
            if objective == "Q_r":
                loss = -th.min(*model.policy.critic(obs, actions)).mean()
            elif objective == "Q_u":
                assert isinstance(model, MOSAIC)
                loss = -th.min(*model.policy.critic_u(obs, actions)).mean()
            else:
                loss = log_prob.mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        done_steps = step
        returns.append(real_return(model, env_id, n_episodes))
    return returns


def write_table(lines: list[str], out: str | None, append: bool) -> None:
    """Write the results ``lines`` to ``out`` atomically (after its current text with ``append``), or print them."""
    if out is None:
        print("\n".join(lines))
        return
    previous = ""
    if append and os.path.exists(out):
        with open(out) as file:
            previous = file.read() + "\n"
    write_text_atomically(out, previous + "\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="Hopper-v4")
    parser.add_argument("--dataset", required=True, help="the .npz the pool was trained on (its states are the batches)")
    parser.add_argument("--pool", action="append", default=[], help="LABEL=PATH of a pool zip; repeatable")
    parser.add_argument("--mopo", action="append", default=[], help="LABEL=PATH of a MOPO zip; repeatable")
    parser.add_argument("--policies", type=int, default=3, help="first policies of each pool")
    parser.add_argument("--steps", type=int, nargs="+", default=[5, 15, 30])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None)
    parser.add_argument("--append", action="store_true", help="add this run's table to --out instead of replacing it")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    states = load_dataset(args.dataset, env_id=args.env).observations.astype(np.float32)
    steps = sorted(args.steps)
    header = " | ".join(f"{objective} after {'/'.join(map(str, steps))}" for objective in OBJECTIVES)
    lines = [
        f"# Pure ascent on one objective from pool policies ({args.env}, critics fixed)",
        "",
        "Command: `python benchmarks/bench_critic_ascent.py " + shlex.join(sys.argv[1:] if argv is None else argv) + "`",
        "",
        f"Real return of {args.episodes} deterministic episodes (seeds 10000+) before and after k Adam steps.",
        "",
        f"| pool | policy | gradient updates | return before | {header} |",
        "|---|---|---|---|" + "---|" * len(OBJECTIVES),
    ]
    for spec in args.pool:
        label, _, path = spec.rpartition("=")
        pool = ParetoPool.load(path)
        for entry in list(pool)[: args.policies]:
            before = real_return(MOSAIC.load(io.BytesIO(entry.model_bytes), device="cpu"), args.env, args.episodes)
            cells = []
            for objective in OBJECTIVES:
                model = MOSAIC.load(io.BytesIO(entry.model_bytes), device="cpu")
                after = ascend(model, objective, states, steps, args.env, args.episodes, args.seed)
                cells.append(" / ".join(f"{value:.0f}" for value in after))
            lines.append(f"| {label or path} | {entry.name} | {entry.step:,} | {before:.0f} | " + " | ".join(cells) + " |")
            print(lines[-1], flush=True)
    for spec in args.mopo:
        label, _, path = spec.rpartition("=")
        before = real_return(MOPO.load(path, device="cpu"), args.env, args.episodes)
        cells = []
        for objective in OBJECTIVES:
            if objective == "Q_u":
                cells.append("n/a")
                continue
            after = ascend(MOPO.load(path, device="cpu"), objective, states, steps, args.env, args.episodes, args.seed)
            cells.append(" / ".join(f"{value:.0f}" for value in after))
        updates = MOPO.load(path, device="cpu")._n_updates
        lines.append(f"| {label or path} | MOPO | {updates:,} | {before:.0f} | " + " | ".join(cells) + " |")
        print(lines[-1], flush=True)
    write_table(lines, args.out, args.append)
    return 0


if __name__ == "__main__":
    sys.exit(main())
