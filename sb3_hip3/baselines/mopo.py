"""MOPO (Yu et al., 2020): offline SAC on model rollouts whose reward is penalized by the model's uncertainty."""

from typing import Any

from stable_baselines3 import SAC

from sb3_hip3.common.temperature import cap_entropy_coefficient
from sb3_hip3.data import OfflineDataset
from sb3_hip3.dynamics.dyna import DatasetMixedReplayBuffer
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
    The offline dataset enters through the model env's start states and, with ``real_ratio > 0``, as that share of
    every batch (MOPO's own code: 5 %; give the transitions with :meth:`set_dataset`).

    :param env: the model env (its ``reward_fn`` is replaced).
    :param penalty_coef: lambda.
    :param max_ent_coef: upper bound on the tuned alpha (HiP3's Table 6 bound is 1.0); ``None``: unbounded, as SB3's
        SAC and MOPO's own code.
    :param real_ratio: share of each batch drawn from the dataset's real transitions (with their true rewards and
        terminations); 0: model rollouts alone.
    The remaining parameters are SAC's.
    """

    def __init__(
        self,
        policy: str | type,
        env: ModelEnvVecEnv | None,
        penalty_coef: float = 1.0,
        max_ent_coef: float | None = None,
        real_ratio: float = 0.0,
        **kwargs: Any,
    ) -> None:
        # env is None only when SB3's load() rebuilds the model; _setup_model attaches the penalty then.
        if env is not None and not isinstance(env, ModelEnvVecEnv):
            raise TypeError(f"MOPO learns in a ModelEnvVecEnv, got {type(env).__name__}")
        self.penalty_coef = penalty_coef
        self.max_ent_coef = max_ent_coef
        self.real_ratio = real_ratio
        if real_ratio > 0:
            if kwargs.get("replay_buffer_class") not in (None, DatasetMixedReplayBuffer):
                raise ValueError("real_ratio > 0 mixes the dataset in through MOPO's own replay buffer class")
            kwargs["replay_buffer_class"] = DatasetMixedReplayBuffer
            kwargs["replay_buffer_kwargs"] = {**(kwargs.get("replay_buffer_kwargs") or {}), "real_ratio": real_ratio}
        super().__init__(policy, env, **kwargs)  # type: ignore[arg-type]

    def _setup_model(self) -> None:
        super()._setup_model()
        if self.max_ent_coef is not None and self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
            cap_entropy_coefficient(self.ent_coef_optimizer, self.log_ent_coef, self.max_ent_coef)
        self._attach_penalty()

    def set_dataset(self, dataset: OfflineDataset) -> None:
        """
        The real transitions of the ``real_ratio`` share: the dataset's rewards (unpenalized), its true terminations
        and its actions in the policy's scale. Not saved with the model: a loaded MOPO gets it again to go on learning.
        """
        if not isinstance(self.replay_buffer, DatasetMixedReplayBuffer):
            raise ValueError(f"This MOPO mixes no real data (real_ratio={self.real_ratio}): set_dataset has no use")
        if dataset.observations.shape[1:] != self.observation_space.shape:
            raise ValueError(
                f"The dataset's observations have shape {dataset.observations.shape[1:]}, "
                f"the model env's {self.observation_space.shape}"
            )
        if dataset.actions.shape[1:] != self.action_space.shape:
            raise ValueError(
                f"The dataset's actions have shape {dataset.actions.shape[1:]}, the model env's {self.action_space.shape}"
            )
        self.replay_buffer.set_dataset(
            dataset.observations,
            self.policy.scale_action(dataset.actions),
            dataset.rewards,
            dataset.next_observations,
            dataset.terminals,
            seed=self.seed,
        )

    def set_env(self, env: Any, force_reset: bool = True) -> None:
        super().set_env(env, force_reset=force_reset)
        self._attach_penalty()

    def _attach_penalty(self) -> None:
        """Make the model env's reward ``r_hat - penalty_coef * u`` (also after ``load``, with the saved lambda)."""
        if isinstance(self.env, ModelEnvVecEnv):
            self.env.reward_fn = UncertaintyPenalty(self.penalty_coef)
