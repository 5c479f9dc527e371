"""The linear-scalarization pool (the paper's DiME-style comparison, A.7): one SAC per penalty, the same bandit online."""

from collections.abc import Sequence
from typing import Any

from stable_baselines3 import SAC

from sb3_hip3.dynamics.model_env import UncertaintyPenalty
from sb3_hip3.hip3.hip3 import HiP3

#: Default penalties lambda_i of ``r_hat - lambda_i u``: from no pessimism to MOPO's strongest D4RL setting.
DEFAULT_PENALTIES = (0.0, 0.5, 1.0, 2.5, 5.0)


class LinearScalarizationPool(HiP3):
    """
    HiP3 with its offline learner swapped: instead of MOSAIC toward reference vectors, job i trains SB3's SAC on the
    model env with the scalarized reward ``r_hat - lambda_i u`` (MOPO's reward for each lambda_i of ``penalties``).

    Everything else is HiP3's, so the comparison isolates the offline objective: the same blocks and budget per
    job, the same snapshots scored by model rollouts, the same top-K, the same LinUCB fine-tuning online.

    :param penalties: one lambda per job (replaces ``n_reference_vectors``).
    The other parameters are :class:`~sb3_hip3.hip3.HiP3`'s.
    """

    pool_algorithm = SAC

    def __init__(self, env_id: str, penalties: Sequence[float] = DEFAULT_PENALTIES, **kwargs: Any) -> None:
        if kwargs.get("online_objective", "reward") != "reward":
            raise ValueError("The LS pool's arms are SACs with one critic: online_objective must be 'reward'")
        if kwargs.get("pool_trainer", "process") != "process":
            raise ValueError("The LS pool's learners are SACs, which do not train in lockstep: pool_trainer must be 'process'")
        if kwargs.get("critic_init", "zero") != "zero":
            raise ValueError("critic_init starts MOSAIC's two critic pairs; the LS pool's SACs keep SB3's: use 'zero'")
        if kwargs.get("shared_start_blocks", 0):
            raise ValueError(
                "The LS pool's SACs each maximize their own penalized reward, which no one start shares: "
                "shared_start_blocks must be 0"
            )
        kwargs["n_reference_vectors"] = len(penalties)
        super().__init__(env_id, **kwargs)
        self.penalties = tuple(float(penalty) for penalty in penalties)
        self.config["penalties"] = list(self.penalties)

    def _job_overrides(self, index: int) -> dict[str, Any]:
        return {"algorithm": SAC, "reward_fn": UncertaintyPenalty(self.penalties[index])}
