"""Learning curves on a real env: mean return and D4RL normalized score at fixed points of the online budget."""

import time
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.type_aliases import PolicyPredictor

from sb3_hip3.common.scores import normalized_score

#: The columns of an evaluation record (``evaluations.csv``).
EVALUATION_COLUMNS = ("online_steps", "return", "return_std", "normalized_score")
#: Learner steps after the offline-to-online switch at which a fine-tuned method is also evaluated (``switch.csv``):
#: where a pre-trained policy's first online updates help or hurt.
SWITCH_STEPS = (100, 250, 500, 1000, 2000)
#: Offset between a run's seed and the seed of its evaluation episodes, so that they differ from the training env's.
EVAL_SEED_OFFSET = 10_000


def evaluation_seed(seed: int | None) -> int | None:
    """The evaluation episodes' seed of a run seeded ``seed`` (the same for every method run with that seed)."""
    return None if seed is None else seed + EVAL_SEED_OFFSET


class EvaluationCallback(BaseCallback):
    """
    Every ``eval_freq`` steps (and before the first and after the last) the mean return of ``n_eval_episodes``
    deterministic episodes of ``policy`` on ``eval_env``, with its D4RL normalized score.

    Records :data:`EVALUATION_COLUMNS` and ``learner_steps`` (this learner's own steps, 0 before its first update) in
    ``records`` and logs ``eval/mean_reward`` and ``eval/normalized_score``. The evaluation episodes are measurement, not
    part of the learner's budget.

    :param eval_env: the env to evaluate on (a ``Monitor``-wrapped env avoids SB3's warning).
    :param env_id: id or family the normalized score refers to.
    :param eval_freq: steps between evaluations, in units of ``online_steps``.
    :param n_eval_episodes: episodes per evaluation (PROTOCOL.md: 10).
    :param policy: what acts (anything with SB3's ``predict``); default: the learner itself. One that counts the
        states each of its arms acted in (``predicted_arm_steps``, an int array, as :class:`~sb3_hip3.HiP3`) has the
        evaluation's counts recorded and logged too (``arm<k>_steps``, ``eval/arm<k>_steps``).
    :param step_offset: real steps spent before this learner started (e.g. HiP3's top-K rollouts), added to its
        ``num_timesteps`` so that ``online_steps`` counts the whole budget.
    :param steps_per_call: learner timesteps per ``online_steps`` unit (a model VecEnv's n_envs, for MOSAIC).
    :param eval_seed: when given, the eval env is reseeded with it before every evaluation, so every evaluation (and
        every method evaluated with the same seed) plays the same start states; ``None`` keeps the env's own RNG.
    :param switch_steps: learner steps at which to evaluate as well, off the ``eval_freq`` grid (e.g.
        :data:`SWITCH_STEPS` for a method that starts from an offline policy).
    """

    def __init__(
        self,
        eval_env: gym.Env,
        env_id: str,
        eval_freq: int,
        n_eval_episodes: int = 10,
        policy: PolicyPredictor | None = None,
        step_offset: int = 0,
        steps_per_call: int = 1,
        eval_seed: int | None = None,
        switch_steps: tuple[int, ...] = (),
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        self.eval_env = eval_env
        self.env_id = env_id
        self.eval_freq = eval_freq
        self.n_eval_episodes = n_eval_episodes
        self.policy = policy
        self.step_offset = step_offset
        self.steps_per_call = steps_per_call
        self.eval_seed = eval_seed
        self.switch_steps = frozenset(int(step) for step in switch_steps)
        self.records: list[dict[str, Any]] = []

    @property
    def learner_steps(self) -> int:
        return self.num_timesteps // self.steps_per_call

    @property
    def online_steps(self) -> int:
        return self.step_offset + self.learner_steps

    def evaluate(self) -> dict[str, Any]:
        start = time.perf_counter()
        policy = self.policy if self.policy is not None else self.model
        if self.eval_seed is not None:
            # evaluate_policy's own reset then continues from this seeded RNG state: the same episodes every time.
            self.eval_env.reset(seed=self.eval_seed)
        counts_before = np.array(getattr(policy, "predicted_arm_steps", []), dtype=np.int64)
        returns, _ = evaluate_policy(
            policy, self.eval_env, n_eval_episodes=self.n_eval_episodes, deterministic=True, return_episode_rewards=True
        )
        mean_return = float(np.mean(returns))
        record: dict[str, Any] = {
            "online_steps": self.online_steps,
            "learner_steps": self.learner_steps,
            "return": mean_return,
            "return_std": float(np.std(returns)),
            "normalized_score": float(normalized_score(self.env_id, mean_return)),
        }
        if hasattr(policy, "predicted_arm_steps"):
            # What deployment acted with: which arms, in how many of the evaluation's states.
            counts = np.asarray(policy.predicted_arm_steps, dtype=np.int64)
            before = np.zeros_like(counts)
            before[: len(counts_before)] = counts_before[: len(counts)]
            for arm, steps in enumerate((counts - before).tolist()):
                record[f"arm{arm}_steps"] = steps
                self.logger.record(f"eval/arm{arm}_steps", steps)
        self.records.append(record)
        self.logger.record("eval/mean_reward", mean_return)
        self.logger.record("eval/normalized_score", record["normalized_score"])
        self.logger.record("eval/time_s", time.perf_counter() - start)
        return record

    def _on_training_start(self) -> None:
        self.evaluate()

    def _on_step(self) -> bool:
        # On the grid of online steps, not of this learner's steps: runs whose budget starts later (HiP3's top-K
        # rollouts) are evaluated at the same points as the others.
        due = self.online_steps % self.eval_freq == 0 or self.learner_steps in self.switch_steps
        if due and self.records[-1]["online_steps"] != self.online_steps:
            self.evaluate()
        return True

    def _on_training_end(self) -> None:
        if self.records[-1]["online_steps"] != self.online_steps:
            self.evaluate()
