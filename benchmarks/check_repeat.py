"""
Whether one benchmark online job repeats: the job, as ``python -m sb3_hip3.benchmark`` runs it, several times in fresh
processes (all at once, or one after another), each fingerprinting its learner as it goes; the table says where the
runs first part, and in what.

    python benchmarks/check_repeat.py --preset mini --method mbpo --cell halfcheetah-random --task same --seed 0 \
        --runs 2 --out benchmarks/results/repeat-mbpo-halfcheetah-random.md

Fingerprints (SHA-256, 12 hex digits): every real step, the observation the env returned and the action taken; every
``--every`` steps, the actor's and the critics' parameters (with the temperature) and the world model's parameters and
input normalizer. A run that parts first in the observations with equal networks points at the env; first in the world
model, at its fit; first in the actor or critics with an equal model and equal data, at the SAC update.

Only methods whose online job reads no artifact (``sac``, ``mbpo``): their job needs nothing but the dataset folder.
Each run has its own results folder under a temporary directory, one torch thread, as the runner's workers.
"""

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from typing import Any

import numpy as np

from sb3_hip3.benchmark import FAMILY_ENV_IDS
from sb3_hip3.common.io import write_text_atomically


def digest(*arrays: Any) -> str:
    """12 hex digits of SHA-256 over the arrays' bytes (tensors are moved to the CPU first)."""
    sha = hashlib.sha256()
    for array in arrays:
        if hasattr(array, "detach"):
            array = array.detach().cpu().numpy()
        sha.update(np.ascontiguousarray(array).tobytes())
    return sha.hexdigest()[:12]


def worker(job_args: dict[str, Any], trace_path: str, every: int) -> None:
    """Run the job in this process with a fingerprinting callback in front of the runner's own."""
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList

    from sb3_hip3.benchmark import runners
    from sb3_hip3.benchmark.protocol import Job
    from sb3_hip3.benchmark.runners import execute
    from sb3_hip3.benchmark.store import Layout

    class Fingerprint(BaseCallback):
        def __init__(self, file: Any) -> None:
            super().__init__()
            self.file = file

        def _on_step(self) -> bool:
            row: dict[str, Any] = {
                "step": self.num_timesteps,
                "obs": digest(self.locals["new_obs"]),
                "action": digest(self.locals["actions"]),
            }
            if self.num_timesteps % every == 0:
                model = self.model
                row["actor"] = digest(*model.actor.parameters())
                row["critic"] = digest(*model.critic.parameters(), *model.critic_target.parameters(), model.log_ent_coef)
                ensemble = getattr(model, "ensemble", None)
                if ensemble is not None:
                    row["model"] = digest(*ensemble.network.parameters(), ensemble.input_mean, ensemble.input_std)
            self.file.write(json.dumps(row) + "\n")
            return True

    learn_online = runners.learn_online

    def fingerprinted(model: Any, *args: Any, **kwargs: Any) -> Any:
        learn = model.learn
        trace = open(trace_path, "w")

        def learn_with_fingerprints(total_timesteps: int, callback: Any = None, **learn_kwargs: Any) -> Any:
            return learn(total_timesteps, callback=CallbackList([Fingerprint(trace), callback]), **learn_kwargs)

        model.learn = learn_with_fingerprints
        try:
            return learn_online(model, *args, **kwargs)
        finally:
            trace.close()

    runners.learn_online = fingerprinted
    job = Job("online", job_args["method"], job_args["env_id"], job_args["dataset"], job_args["seed"], job_args["task"])
    layout = Layout(job_args["root"], job_args["data_dir"], job_args["preset"])
    execute(job, layout, job_args["preset"])


def first_difference(traces: list[list[dict[str, Any]]]) -> tuple[int | None, list[str]]:
    """The first step at which any run's fingerprints differ from run 0's, and which fingerprints differ there."""
    for rows in zip(*traces):
        keys = [key for key in rows[0] if key != "step" and any(row.get(key) != rows[0][key] for row in rows[1:])]
        if keys:
            return rows[0]["step"], keys
    return None, []


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="mini")
    parser.add_argument("--method", default="mbpo", choices=("sac", "mbpo"))
    parser.add_argument("--cell", default="halfcheetah-random", help="<family>-<dataset>")
    parser.add_argument("--task", default="same", choices=("same", "novel"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument("--sequential", action="store_true", help="one run after another instead of all at once")
    parser.add_argument("--every", type=int, default=50, help="real steps between network fingerprints")
    parser.add_argument("--data-dir", default="../shared/datasets")
    parser.add_argument("--out", default=None, help="markdown table to write (default: print only)")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        job_args = json.loads(args.worker)
        worker(job_args, job_args["trace"], args.every)
        return
    family, dataset = args.cell.split("-", 1)
    work = tempfile.mkdtemp(prefix="check-repeat-")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    processes, paths = [], []
    for run in range(args.runs):
        job_args = {
            "method": args.method, "env_id": FAMILY_ENV_IDS[family], "dataset": dataset, "seed": args.seed,
            "task": args.task, "preset": args.preset, "data_dir": os.path.abspath(args.data_dir),
            "root": os.path.join(work, f"run{run}", args.preset), "trace": os.path.join(work, f"trace{run}.jsonl"),
        }  # fmt: skip
        command = [sys.executable, __file__, "--every", str(args.every), "--worker", json.dumps(job_args)]
        paths.append((job_args["trace"], job_args["root"]))
        process = subprocess.Popen(command, env=env)
        if args.sequential:
            process.wait()
        processes.append(process)
    if any(process.wait() != 0 for process in processes):
        raise SystemExit(f"a run failed: see the logs under {work}")
    traces = [[json.loads(line) for line in open(trace)] for trace, _ in paths]
    results = []
    for _, root in paths:
        (name,) = os.listdir(os.path.join(root, "jobs"))
        with open(os.path.join(root, "jobs", name, "done.json")) as file:
            results.append(json.load(file))
    step, keys = first_difference(traces)
    mode = "one after another" if args.sequential else "all at once"
    lines = [
        f"# Does `{results[0]['job']['kind']}-{args.method}-{args.cell}-{args.task}-seed{args.seed}` ({args.preset}) repeat?",
        "",
        f"`python benchmarks/check_repeat.py {' '.join(sys.argv[1:])}`",
        "",
        f"{args.runs} runs in fresh processes, {mode}, one torch thread each.",
        "",
        "| run | wall s | final score | records equal to run 0's |",
        "|---|---|---|---|",
    ]
    for run, result in enumerate(results):
        final = result["records"][-1]["normalized_score"] if result["records"] else float("nan")
        lines.append(f"| {run} | {result['wall_s']:.0f} | {final:.2f} | {result['records'] == results[0]['records']} |")
    lines.append("")
    if step is None:
        lines.append(f"Every fingerprint of the {len(traces[0])} steps is equal across the runs.")
    else:
        lines.append(f"The runs first part at real step {step}, in: {', '.join(keys)}.")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        write_text_atomically(args.out, text)


if __name__ == "__main__":
    main()
