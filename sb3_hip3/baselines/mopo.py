"""MOPO (Yu et al., 2020): offline SAC on model rollouts whose reward is penalized by the model's uncertainty."""

from typing import Any

from stable_baselines3 import SAC

from sb3_hip3.dynamics.model_env import ModelEnvVecEnv, UncertaintyPenalty

#: MOPO's D4RL configs (rollout length h, penalty coefficient lambda) per (env family, dataset kind), read from the
#: authors' repository (tianheyu927/mopo, examples/config/d4rl). Its "mixed" datasets are D4RL's medium-replay.
MOPO_CONFIGS: dict[tuple[str, str], tuple[int, float]] = {
    ("halfcheetah", "random"): (5, 0.5),
    ("halfcheetah", "medium"): (1, 1.0),
    ("halfcheetah", "medium-replay"): (5, 1.0),
    ("halfcheetah", "medium-expert"): (5, 5.0),
    ("hopper", "random"): (5, 1.0),
    ("hopper", "medium"): (5, 5.0),
    ("hopper", "medium-replay"): (5, 1.0),
    ("hopper", "medium-expert"): (5, 1.0),
    ("walker2d", "random"): (1, 1.0),
    ("walker2d", "medium"): (5, 5.0),
    ("walker2d", "medium-replay"): (1, 1.0),
    ("walker2d", "medium-expert"): (1, 2.0),
}
#: The ensemble uncertainty those lambdas were tuned for: MOPO's max_i ||sigma_i|| (``penalty_learned_var``), the
#: ``ProbabilisticEnsemble(uncertainty="aleatoric")`` measure; HiP3's default "disagreement" is on another scale.
MOPO_UNCERTAINTY = "aleatoric"


class MOPO(SAC):
    """
    SAC on a :class:`~sb3_hip3.dynamics.model_env.ModelEnvVecEnv` whose reward becomes ``r_hat - penalty_coef * u``.

    The rollout length h is the model env's ``horizon``; :data:`MOPO_CONFIGS` has MOPO's (h, lambda) per dataset, which
    fit u as MOPO measures it: build the model env on an ensemble with ``uncertainty=MOPO_UNCERTAINTY``.
    The offline dataset enters through the model env's start states; MOPO's 5 % of real transitions per batch are not
    mixed in here (the same choice as HiP3's MOSAIC, which learns from model rollouts alone).

    :param env: the model env (its ``reward_fn`` is replaced).
    :param penalty_coef: lambda.
    The remaining parameters are SAC's.
    """

    def __init__(self, policy: str | type, env: ModelEnvVecEnv | None, penalty_coef: float = 1.0, **kwargs: Any) -> None:
        # env is None only when SB3's load() rebuilds the model; _setup_model attaches the penalty then.
        if env is not None and not isinstance(env, ModelEnvVecEnv):
            raise TypeError(f"MOPO learns in a ModelEnvVecEnv, got {type(env).__name__}")
        self.penalty_coef = penalty_coef
        super().__init__(policy, env, **kwargs)  # type: ignore[arg-type]

    def _setup_model(self) -> None:
        super()._setup_model()
        self._attach_penalty()

    def set_env(self, env: Any, force_reset: bool = True) -> None:
        super().set_env(env, force_reset=force_reset)
        self._attach_penalty()

    def _attach_penalty(self) -> None:
        """Make the model env's reward ``r_hat - penalty_coef * u`` (also after ``load``, with the saved lambda)."""
        if isinstance(self.env, ModelEnvVecEnv):
            self.env.reward_fn = UncertaintyPenalty(self.penalty_coef)
