"""
HiP3's online stage (Algorithm 1, lines 17-27): a contextual bandit picks, at every real step, which of the top-K
pool policies acts, and that policy alone is then updated with SAC on batches from D_E and D_M.

:class:`HierarchicalSAC` is SB3's SAC whose acting and learning policy is swapped to the chosen arm before each step;
:class:`BanditCallback` makes the choice (line 22-23) and feeds the bandit the reward (line 25). The model side
(lines 18-21) is :class:`sb3_hip3.dynamics.dyna.DynaCallback`, with the bandit's mixture of arms acting in the rollouts.
"""

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.utils import get_parameters_by_name

from sb3_hip3.common.bandits import BaseBandit
from sb3_hip3.common.temperature import cap_entropy_coefficient


@dataclass
class Arm:
    """One pool policy being fine-tuned: its networks (actor, Q_r critic pair) and its own SAC temperature."""

    policy: BasePolicy
    log_ent_coef: th.Tensor
    ent_coef_optimizer: th.optim.Adam


class HierarchicalSAC(SAC):
    """
    SAC over a set of arms: :meth:`select_arm` makes one arm's policy the one SB3 acts with and trains.

    Each arm keeps its actor, its critic pair (the offline ``Q_r`` critic of a MOSAIC policy is the warm start of the
    online critic) with their optimizers, and its own entropy temperature. All arms share the replay buffer, so every
    real transition serves every arm. The optimizers start with empty Adam moments: the offline ones were measured
    on another objective (MOSAIC's actor sees ``Q_r`` divided by the reward range), and carried over they would
    scale the first online steps by that ratio.

    ``save`` (SB3's) writes the active arm only; :meth:`sb3_hip3.HiP3.save` keeps every arm.

    :param arm_models: the SB3 models whose policies become the arms (MOSAIC snapshots from the pool, or SACs).
    :param env: the online env (one env: the bandit decides per step).
    :param ent_coef_init: initial temperature of each arm; ``None`` takes a MOSAIC arm's learned alpha, rescaled from
        its reward-range units back to reward units.
    :param max_ent_coef: upper bound on every arm's temperature (Table 6: 1.0), the initial one included; ``None``:
        unbounded.
    :param kwargs: SAC's arguments (learning rate, batch size, gradient_steps, replay buffer class ...).
    """

    def __init__(
        self,
        arm_models: Sequence[Any],
        env: GymEnv,
        ent_coef_init: float | None = None,
        max_ent_coef: float | None = None,
        **kwargs: Any,
    ) -> None:
        if len(arm_models) == 0:
            raise ValueError("HierarchicalSAC needs at least one arm")
        first = arm_models[0]
        kwargs.setdefault("policy_kwargs", first.policy_kwargs)
        super().__init__(type(first.policy), env, **kwargs)
        if self.n_envs != 1:
            raise ValueError(f"The bandit picks one policy per real step: the online env must be one env, got {self.n_envs}")
        self.max_ent_coef = max_ent_coef
        self.arms = [self._make_arm(model, ent_coef_init) for model in arm_models]
        self.active_arm = 0
        self.select_arm(0)

    def _make_arm(self, model: Any, ent_coef_init: float | None) -> Arm:
        policy = model.policy.to(self.device)
        for optimizer in (policy.actor.optimizer, policy.critic.optimizer):
            optimizer.state.clear()
        if ent_coef_init is None:
            log_alpha = getattr(model, "log_ent_coef", None)
            alpha = 1.0 if log_alpha is None else float(th.exp(log_alpha.detach()).item())
            scale = model.reward_scale() if hasattr(model, "reward_scale") else 1.0
            ent_coef_init = alpha * scale
        log_ent_coef = th.log(th.ones(1, device=self.device) * ent_coef_init).requires_grad_(True)
        optimizer = th.optim.Adam([log_ent_coef], lr=self.lr_schedule(1))
        if self.max_ent_coef is not None:
            cap_entropy_coefficient(optimizer, log_ent_coef, self.max_ent_coef)
        return Arm(policy, log_ent_coef, optimizer)

    def select_arm(self, arm: int) -> None:
        """Make arm ``arm`` the policy that acts at the next step and that the next ``train`` updates."""
        state = self.arms[arm]
        self.active_arm = arm
        self.policy = state.policy  # type: ignore[assignment]
        self._create_aliases()
        self.log_ent_coef = state.log_ent_coef
        self.ent_coef_optimizer = state.ent_coef_optimizer
        self.batch_norm_stats = get_parameters_by_name(self.critic, ["running_"])
        self.batch_norm_stats_target = get_parameters_by_name(self.critic_target, ["running_"])


class BanditCallback(BaseCallback):
    """
    Algorithm 1, lines 22-25, around every real step of a :class:`HierarchicalSAC`.

    Before the step (``on_rollout_start``; ``train_freq`` must be one step) the bandit picks the arm for the current
    state s_t; after it (``on_step``) the bandit is updated with (arm, s_t, r_t). The SAC update that follows the
    step therefore trains the arm that acted. The probabilities over arms at every step are kept in ``probabilities``
    (for the heat map of Fig. 6/12) and ``arms`` records the choices.

    :param bandit: any :class:`~sb3_hip3.common.bandits.BaseBandit` with one arm per policy.
    """

    def __init__(self, bandit: BaseBandit, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.bandit = bandit
        self.probabilities: list[np.ndarray] = []
        self.arms: list[int] = []
        self._context: np.ndarray | None = None

    def _init_callback(self) -> None:
        if not isinstance(self.model, HierarchicalSAC):
            raise TypeError("BanditCallback drives a HierarchicalSAC")
        train_freq = self.model.train_freq
        if not isinstance(train_freq, TrainFreq) or train_freq.frequency != 1 or train_freq.unit != TrainFrequencyUnit.STEP:
            raise ValueError("BanditCallback needs train_freq=1 step: the bandit chooses a policy at every real step")

    def _on_rollout_start(self) -> None:
        self._context = np.asarray(self.model._last_obs, dtype=np.float32)[0]
        self.probabilities.append(self.bandit.probabilities(self._context))
        arm = self.bandit.select(self._context)
        self.arms.append(arm)
        self.model.select_arm(arm)  # type: ignore[attr-defined]

    def _on_step(self) -> bool:
        assert self._context is not None
        reward = float(np.asarray(self.locals["rewards"]).reshape(-1)[0])
        self.bandit.update(self.model.active_arm, self._context, reward)  # type: ignore[attr-defined]
        self.logger.record("bandit/arm", self.model.active_arm)  # type: ignore[attr-defined]
        return True
