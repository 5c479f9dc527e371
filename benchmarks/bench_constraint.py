"""
What the constraint threshold psi does: MOSAIC with each of Eq. 3's five reference vectors, under psi = cos(10 deg)
(this package's default) and psi = -0.999 (Table 6 read literally), on a one-step task whose trade-off is known in
closed form: action a in [-1, 1], reward a, uncertainty 1.5 (a + 1), so with gamma = 0 the normalized objectives of
the deterministic action are J = ((a + 1) / 2, exp(-(a + 1))).

    python benchmarks/bench_constraint.py --steps 1500 --out benchmarks/results/constraint.md

For each run: the learned deterministic action, its closed-form J, the angle between J and v, and the share of
gradient steps spent in the correction stage.
"""

import argparse
import sys

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_hip3.common.io import write_text_atomically
from sb3_hip3.common.pareto import reference_vectors
from sb3_hip3.envs.tradeoff import OneStepTradeoffEnv
from sb3_hip3.mosaic import MOSAIC
from sb3_hip3.mosaic.mosaic import DEFAULT_CONSTRAINT_THRESHOLD


class StageRecorder(BaseCallback):
    """Collects the logged share of ascent steps of every training call."""

    def __init__(self) -> None:
        super().__init__()
        self.stages: list[float] = []

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        value = self.model.logger.name_to_value.get("train/stage")
        if value is not None:
            self.stages.append(value)


def closed_form_objectives(a: float) -> np.ndarray:
    return np.array([(a + 1.0) / 2.0, np.exp(-(a + 1.0))])


def angle(u: np.ndarray, v: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)), -1.0, 1.0))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    th.set_num_threads(1)
    rows = []
    for psi in (DEFAULT_CONSTRAINT_THRESHOLD, -0.999):
        for v in reference_vectors(5, 0.1, 0.9):
            model = MOSAIC(
                "MlpPolicy",
                OneStepTradeoffEnv(),
                reference_vector=v,
                constraint_threshold=psi,
                gamma=0.0,
                reward_bounds=(-1.0, 1.0),
                learning_starts=64,
                batch_size=64,
                ent_coef="auto_0.1",
                policy_kwargs={"net_arch": [32, 32]},
                seed=args.seed,
                device="cpu",
            )
            recorder = StageRecorder()
            model.learn(args.steps, callback=recorder)
            a = float(model.predict(np.zeros((1, 1), dtype=np.float32), deterministic=True)[0].item())
            j = closed_form_objectives(a)
            correction_share = 1.0 - float(np.mean(recorder.stages)) if recorder.stages else float("nan")
            rows.append((psi, v, a, j, angle(j, v), correction_share))
            print(f"psi={psi:+.3f} v=({v[0]:.1f}, {v[1]:.1f}): a={a:+.3f} J=({j[0]:.3f}, {j[1]:.3f})")

    lines = [
        "# The constraint threshold psi: where MOSAIC lands for each reference vector",
        "",
        "Command: `python " + " ".join(["benchmarks/bench_constraint.py", *sys.argv[1:]]) + "`",
        "",
        "One-step task, reward a, uncertainty 1.5 (a + 1), gamma 0: the normalized objectives of action a are "
        "J = ((a + 1) / 2, exp(-(a + 1))), every a in [-1, 1] Pareto-optimal. Reference vectors by Eq. 3 with n = 5, "
        f"(tau_a, tau_b) = (0.1, 0.9); {args.steps} environment steps of MOSAIC per run, seed {args.seed}.",
        "",
        "| psi | v | learned a | J_r | J_u | angle(J, v) (deg) | correction-stage share |",
        "|---|---|---|---|---|---|---|",
    ]
    for psi, v, a, j, theta, share in rows:
        cells = [f"{psi:+.3f}", f"({v[0]:.1f}, {v[1]:.1f})", f"{a:+.3f}", f"{j[0]:.3f}", f"{j[1]:.3f}"]
        cells += [f"{theta:.1f}", f"{share:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    spreads = {psi: np.ptp([a for p, _, a, _, _, _ in rows if p == psi]) for psi in (DEFAULT_CONSTRAINT_THRESHOLD, -0.999)}
    lines += [
        "",
        f"Spread of the learned actions over the five reference vectors: {spreads[DEFAULT_CONSTRAINT_THRESHOLD]:.2f} with "
        f"psi = {DEFAULT_CONSTRAINT_THRESHOLD:.3f}, {spreads[-0.999]:.2f} with psi = -0.999.",
        "",
    ]
    if args.out:
        write_text_atomically(args.out, "\n".join(lines))


if __name__ == "__main__":
    main()
