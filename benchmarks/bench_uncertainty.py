"""
Which uncertainty u and which kappa make u_hat = exp(-u / kappa) informative on every env family.

For each dataset: fit the preset's ensemble to early stopping (no epoch cap), then measure, for each of the
ensemble's uncertainty measures (``aleatoric`` = A.4 literally, ``total``, ``disagreement``), u on dataset
transitions ("data") and off them, and u_hat under two kappas:
the fixed 1.5 of P3 and ``kappa="auto"`` (HiP3's default: ``median u on the data / ln 2``, so the data's median
u_hat is 0.5 whatever the units of u). Two probes off the data: the same states with uniformly random actions
("actions"; on a random dataset these are still the data's actions), and the data's actions at states moved by one
data standard deviation per dimension, in a random direction ("states"). A useful pessimism signal has its data
median u_hat in [0.2, 0.8] and falls off the data: ``AUC`` is the probability that a random data transition has a
higher u_hat than a random probe transition (0.5: no signal, 1: always higher).

    python benchmarks/bench_uncertainty.py --preset mini --out benchmarks/results/uncertainty.md \\
        ../shared/datasets/hopper-random.npz ../shared/datasets/halfcheetah-random.npz ...

A dataset's file name gives its env (``hopper-*`` -> Hopper-v4). Fitted ensembles and each dataset's rows are cached
in ``--cache``, so a stopped run resumes with the next dataset.
"""

import argparse
import json
import os
import shlex
import sys
import time

import numpy as np
import pandas as pd
import torch as th
from bench_critic_ascent import write_table

from sb3_hip3.common.io import write_text_atomically
from sb3_hip3.common.uncertainty import auto_kappa
from sb3_hip3.data import load_dataset
from sb3_hip3.dynamics import ProbabilisticEnsemble
from sb3_hip3.dynamics.ensemble import UNCERTAINTY_MEASURES
from sb3_hip3.hyperparameters import load_hyperparams

ENV_IDS = {"hopper": "Hopper-v4", "halfcheetah": "HalfCheetah-v4", "walker2d": "Walker2d-v4"}
N_PROBE = 5000


def rank_auc(inside: np.ndarray, outside: np.ndarray) -> float:
    """P(a random ``inside`` value > a random ``outside`` one), ties counted half (Mann-Whitney U / n m)."""
    values = np.concatenate([inside, outside])
    ranks = pd.Series(values).rank().to_numpy()
    n, m = len(inside), len(outside)
    return float((ranks[:n].sum() - n * (n + 1) / 2) / (n * m))


def fitted_ensemble(path: str, env_id: str, preset: str, cache: str, seed: int) -> tuple[ProbabilisticEnsemble, dict]:
    settings = load_hyperparams("hip3", env_id, preset=preset)
    name = os.path.basename(path).removesuffix(".npz")
    cached = os.path.join(cache, f"{preset}-{name}-seed{seed}.pt")
    dataset = load_dataset(path, env_id=env_id)
    if os.path.exists(cached):
        with open(cached + ".json") as file:
            return ProbabilisticEnsemble.load(cached, device="cpu"), json.load(file)
    ensemble = ProbabilisticEnsemble(
        dataset.observation_space, dataset.action_space, seed=seed, device="cpu", **settings["ensemble_kwargs"]
    )
    start = time.perf_counter()
    metrics = ensemble.fit(dataset, **settings["model_fit_kwargs"])
    os.makedirs(cache, exist_ok=True)
    fit = {"epochs": metrics["epochs"], "fit_s": time.perf_counter() - start}
    write_text_atomically(cached + ".json", json.dumps(fit))
    ensemble.save(cached)
    return ensemble, fit


def measure(path: str, preset: str, cache: str, seed: int) -> list[dict]:
    name = os.path.basename(path).removesuffix(".npz")
    rows_path = os.path.join(cache, f"{preset}-{name}-seed{seed}.json")
    if os.path.exists(rows_path):
        with open(rows_path) as file:
            return json.load(file)
    env_id = ENV_IDS[name.split("-")[0]]
    ensemble, fit = fitted_ensemble(path, env_id, preset, cache, seed)
    dataset = load_dataset(path, env_id=env_id)
    rng = np.random.default_rng(seed)
    rows = rng.choice(len(dataset.observations), size=min(N_PROBE, len(dataset.observations)), replace=False)
    states, actions = dataset.observations[rows], dataset.actions[rows]
    low, high = dataset.action_space.low, dataset.action_space.high
    random_actions = rng.uniform(low, high, size=actions.shape).astype(np.float32)
    direction = rng.normal(size=states.shape)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True) / np.sqrt(states.shape[1])
    moved_states = (states + direction * dataset.observations.std(axis=0)).astype(np.float32)
    results = []
    for measure_name in UNCERTAINTY_MEASURES:
        ensemble.uncertainty = measure_name
        u_data = ensemble.predict(states, actions, deterministic=True)[2]
        u_actions = ensemble.predict(states, random_actions, deterministic=True)[2]
        u_states = ensemble.predict(moved_states, actions, deterministic=True)[2]
        for kappa_name, kappa in (("1.5", 1.5), ("auto", auto_kappa(u_data))):
            hat = {key: np.exp(-u / kappa) for key, u in (("data", u_data), ("actions", u_actions), ("states", u_states))}
            results.append(
                {
                    "dataset": name,
                    "uncertainty": measure_name,
                    "kappa": kappa_name,
                    "kappa value": round(kappa, 4),
                    "median u data": round(float(np.median(u_data)), 4),
                    "median u_hat data": round(float(np.median(hat["data"])), 3),
                    "median u_hat actions": round(float(np.median(hat["actions"])), 3),
                    "median u_hat states": round(float(np.median(hat["states"])), 3),
                    "AUC actions": round(rank_auc(hat["data"], hat["actions"]), 3),
                    "AUC states": round(rank_auc(hat["data"], hat["states"]), 3),
                    "fit epochs": fit["epochs"],
                    "fit s": round(fit["fit_s"], 1),
                }
            )
    write_text_atomically(rows_path, json.dumps(results))
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("datasets", nargs="+")
    parser.add_argument("--preset", default="mini")
    parser.add_argument("--cache", default=os.path.join("benchmarks", "results", "artifacts-uncertainty"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    th.set_num_threads(1)
    rows = []
    for path in args.datasets:
        rows += measure(path, args.preset, args.cache, args.seed)
        print(pd.DataFrame(rows).tail(6).to_string(index=False), flush=True)
        table = pd.DataFrame(rows)
        header = "| " + " | ".join(table.columns) + " |"
        lines = [header, "|" + "---|" * len(table.columns)]
        lines += ["| " + " | ".join(str(value) for value in row) + " |" for row in table.itertuples(index=False)]
        intro = ["# u_hat on and off the data", "", f"`{shlex.join(['python', *sys.argv])}`", "", __doc__.strip(), ""]
        write_table(intro + lines, args.out, append=False)


if __name__ == "__main__":
    main()
