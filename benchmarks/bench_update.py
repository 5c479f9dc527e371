"""
Gradient updates per second of MOSAIC and of SB3's SAC: same batch (256), same networks, same data, same process,
for each torch thread setting and hidden-layer width. The ratio SAC / MOSAIC updates per second is the figure.

    python benchmarks/bench_update.py --threads 1 2 --units 128 256 --out benchmarks/results/update.md

MOSAIC is timed in both of its stages: ascent (forced with constraint_threshold=-1), with exact MGDA
(ascent_gram="parameters": two backward passes through actor and critics and one through the actor) and with MGDA-UB
(ascent_gram="actions": two critic-only backward passes and one through the actor), and correction (one backward pass
through actor and critic; forced with constraint_threshold=1.01). All do twice SAC's critic work.

A second table asks whether MOSAIC's four critics (the Q_r and Q_u twins) pay for being one batched network: one
forward and one backward of the four TD losses as four SB3 MLPs, against the same four evaluated as one network
(their weights stacked on a leading axis, ``torch.baddbmm``), both in one autograd pass.

``--label`` names the code measured (the package imported: run it with ``PYTHONPATH=<an older checkout>`` for a
"before" figure); ``--append`` adds this run's rows to the file instead of replacing it.
"""

import argparse
import os
import platform
import shlex
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure
from torch import nn

import sb3_hip3
from sb3_hip3.common.io import write_text_atomically
from sb3_hip3.mosaic import MOSAIC

OBSERVATION_DIM, ACTION_DIM, BATCH = 11, 3, 256


class RandomTransitionsEnv(gym.Env):
    """Hopper-shaped random transitions with an uncertainty in the info: a data source, not a task."""

    observation_space = spaces.Box(-np.inf, np.inf, (OBSERVATION_DIM,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.normal(size=OBSERVATION_DIM).astype(np.float32), {}

    def step(self, action):
        obs = self.np_random.normal(size=OBSERVATION_DIM).astype(np.float32)
        terminated = bool(self.np_random.random() < 0.01)
        return obs, float(self.np_random.normal()), terminated, False, {"uncertainty": float(self.np_random.random())}


def updates_per_second(model, gradient_steps: int, batch_size: int, repeats: int) -> float:
    """Best of ``repeats`` timings of ``model.train(gradient_steps)``, in updates per second."""
    model.train(gradient_steps=10, batch_size=batch_size)
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        model.train(gradient_steps=gradient_steps, batch_size=batch_size)
        best = min(best, time.perf_counter() - start)
    return gradient_steps / best


def build(algo: str, buffer_steps: int, units: int, **kwargs):
    common = {"batch_size": BATCH, "learning_starts": buffer_steps, "policy_kwargs": {"net_arch": [units, units]}}
    model = algo_class(algo)("MlpPolicy", RandomTransitionsEnv(), device="cpu", seed=0, **common, **kwargs)
    model.learn(buffer_steps)
    model.set_logger(configure(None, []))
    return model


def algo_class(algo: str):
    return SAC if algo == "sac" else MOSAIC


def four_critic_passes_per_second(units: int, passes: int, repeats: int) -> dict[str, float]:
    """
    Forward and backward passes per second of four critic MLPs ``(obs + act) -> units -> units -> 1`` on one batch,
    as four modules and as one network of stacked weights (best of ``repeats`` interleaved timings each).
    """
    generator = th.Generator().manual_seed(0)
    inputs = th.randn(BATCH, OBSERVATION_DIM + ACTION_DIM, generator=generator)
    targets = th.randn(4, BATCH, 1, generator=generator)
    sizes = [OBSERVATION_DIM + ACTION_DIM, units, units, 1]
    critics = [
        nn.Sequential(nn.Linear(sizes[0], units), nn.ReLU(), nn.Linear(units, units), nn.ReLU(), nn.Linear(units, 1))
        for _ in range(4)
    ]
    layers = [[module for module in critic if isinstance(module, nn.Linear)] for critic in critics]
    stacked = [
        (
            nn.Parameter(th.stack([critic[k].weight.detach().T for critic in layers])),
            nn.Parameter(th.stack([critic[k].bias.detach()[None] for critic in layers])),
        )
        for k in range(len(sizes) - 1)
    ]

    def separate() -> None:
        loss = sum(((critic(inputs) - targets[i]) ** 2).mean() for i, critic in enumerate(critics))
        loss.backward()

    def batched() -> None:
        hidden = inputs.expand(4, *inputs.shape)
        for k, (weight, bias) in enumerate(stacked):
            hidden = th.baddbmm(bias, hidden, weight)
            if k + 1 < len(stacked):
                hidden = th.relu(hidden)
        ((hidden - targets) ** 2).mean(dim=(1, 2)).sum().backward()

    rates = {"four modules": 0.0, "one batched network": 0.0}
    for _ in range(repeats):
        for name, step in (("four modules", separate), ("one batched network", batched)):
            for _ in range(10):
                step()
            start = time.perf_counter()
            for _ in range(passes):
                step()
            rates[name] = max(rates[name], passes / (time.perf_counter() - start))
    return rates


def table_rows(markdown: str) -> list[list[str]]:
    """The body rows of each markdown table in ``markdown``, in order (what ``--append`` keeps)."""
    tables: list[list[str]] = []
    rows: list[str] | None = None
    for line in markdown.split("\n"):
        if line.startswith("|---"):
            rows = []
            tables.append(rows)
        elif rows is not None and line.startswith("|"):
            rows.append(line)
        else:
            rows = None
    return tables


def code_revision() -> str:
    """The measured package's folder and git commit (``+`` when its tree has uncommitted changes)."""
    folder = os.path.dirname(os.path.dirname(os.path.abspath(sb3_hip3.__file__)))
    try:
        commit = subprocess.run(["git", "-C", folder, "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
        dirty = subprocess.run(["git", "-C", folder, "status", "--porcelain", "sb3_hip3"], capture_output=True, text=True)
    except OSError:
        return folder
    return f"{commit.stdout.strip()}{'+' if dirty.stdout.strip() else ''}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--units", type=int, nargs="+", default=[256], help="hidden units of actor and critics")
    parser.add_argument("--gradient-steps", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--buffer-steps", type=int, default=5000)
    parser.add_argument("--label", default=None, help="name of the measured code (default: its git commit)")
    parser.add_argument("--out", default=None, help="markdown file to write (atomically)")
    parser.add_argument("--append", action="store_true", help="add this run's rows to --out's tables")
    args = parser.parse_args()
    label = args.label or code_revision()

    update_rows, critic_rows = [], []
    for units in args.units:
        for threads in args.threads:
            th.set_num_threads(threads)
            models = {
                "SAC": build("sac", args.buffer_steps, units),
                "MOSAIC ascent": build("mosaic", args.buffer_steps, units, constraint_threshold=-1.0),
                "MOSAIC ascent MGDA-UB": build(
                    "mosaic", args.buffer_steps, units, constraint_threshold=-1.0, ascent_gram="actions"
                ),
                "MOSAIC correction": build("mosaic", args.buffer_steps, units, constraint_threshold=1.01),
            }
            # Interleave the timings so that a burst of load on the machine hits every model alike.
            rates: dict[str, float] = {name: 0.0 for name in models}
            for _ in range(args.repeats):
                for name, model in models.items():
                    rates[name] = max(rates[name], updates_per_second(model, args.gradient_steps, BATCH, repeats=1))
            sac, ascent, upper_bound, correction = (rates[name] for name in models)
            update_rows.append(
                f"| {label} | {units} | {threads} | {sac:.0f} | {ascent:.0f} | {upper_bound:.0f} | {correction:.0f} "
                f"| {sac / ascent:.2f}x | {sac / upper_bound:.2f}x | {sac / correction:.2f}x |"
            )
            critics = four_critic_passes_per_second(units, args.gradient_steps, args.repeats)
            modules, batched = critics["four modules"], critics["one batched network"]
            critic_rows.append(f"| {units} | {threads} | {modules:.0f} | {batched:.0f} | {modules / batched:.2f}x |")
            print(update_rows[-1], critic_rows[-1], sep="\n")

    update_header = [
        "| code | units | torch threads | SAC (updates/s) | MOSAIC ascent (updates/s) "
        "| MOSAIC ascent, MGDA-UB (updates/s) | MOSAIC correction (updates/s) | cost ratio ascent / SAC "
        "| cost ratio ascent MGDA-UB / SAC | cost ratio correction / SAC |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    critic_header = [
        "| units | torch threads | four modules (passes/s) | one batched network (passes/s) | cost ratio batched / modules |",
        "|---|---|---|---|---|",
    ]
    environment = f"PYTHONPATH={os.environ['PYTHONPATH']} " if os.environ.get("PYTHONPATH") else ""
    commands = [f"- `{environment}python benchmarks/bench_update.py {shlex.join(sys.argv[1:])}`"]
    if args.append and args.out and os.path.exists(args.out):
        with open(args.out) as file:
            old = file.read()
        old_updates, old_critics = table_rows(old)
        update_rows, critic_rows = old_updates + update_rows, old_critics + critic_rows
        commands = [line for line in old.split("\n") if line.startswith("- `")] + commands
    lines = [
        "# MOSAIC vs SAC: gradient updates per second",
        "",
        "Commands, in order:",
        "",
        *commands,
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {th.__version__}, CPU. "
        f"Batch {BATCH}, two hidden layers of `units` in actor and critics, {args.gradient_steps} updates per timing, "
        f"best of {args.repeats} interleaved timings per model. `code` is the measured checkout's commit.",
        "",
        *update_header,
        *update_rows,
        "",
        "A cost ratio is SAC's updates/s over MOSAIC's: how many SAC updates one MOSAIC update costs.",
        "",
        "What the ratios should be if every network pass costs the same (a pass: one MLP's forward on the batch, or "
        "one backward product): SAC 18 per update (actor 1, next actions 1, target twins 2, critic twins 2 + 4 "
        "backward, the actor loss's critic twins 2 + 4 backward, SB3's one backward also computing their weight "
        "gradients, actor backward 2); MOSAIC's ascent 32 (actor 1, next actions 1, four targets 4, four critics 4 + "
        "8 backward, four critics on the policy's actions 4, then G_r and G_u each through their twins' inputs 2 and "
        "the actor 2, and H through the actor 2): 1.78x; MGDA-UB 28 (one actor pass instead of three): 1.56x; "
        "correction 26: 1.44x. Where the measured ratio sits on these, MOSAIC pays for the passes Algorithm 2 needs "
        "and not for Python.",
        "",
        "## The four critics: four modules or one batched network",
        "",
        "One pass is the forward and backward of the four critics' squared errors on one batch, in one autograd "
        "call either way. No package code runs here: each command adds its own rows.",
        "",
        *critic_header,
        *critic_rows,
        "",
    ]
    if args.out:
        write_text_atomically(args.out, "\n".join(lines))


if __name__ == "__main__":
    main()
