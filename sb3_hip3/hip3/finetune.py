"""
HiP3's online stage (Algorithm 1, lines 17-27) as one explicit loop over real steps: :meth:`HierarchicalSAC.learn`.

At every real step t the model side runs when due (lines 18-21, :class:`~sb3_hip3.dynamics.dyna.DynaCallback`
called directly, with the bandit's choice of policy per state acting in the rollouts), the contextual bandit picks
the arm for the current state (lines 22-23), that arm acts (line 24), the bandit learns from its reward (line 25), the
transition joins D_E (line 26) and the arm alone is updated by SAC on batches from D_E and D_M (line 27). SB3's own
pieces do the acting and storing (``collect_rollouts``, one step) and the update (``SAC.train``).
"""

import contextlib
import copy
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, TrainFreq
from stable_baselines3.common.utils import get_parameters_by_name
from stable_baselines3.sac.policies import Actor
from torch import nn

from sb3_hip3.common.bandits import BaseBandit, PolicyExpansionBandit
from sb3_hip3.common.temperature import cap_entropy_coefficient
from sb3_hip3.dynamics.dyna import DynaCallback, MixedReplayBuffer

#: u_hat(s, a) of a batch: observations (batch, obs_dim) and policy-scaled actions (batch, action_dim) to (batch, 1).
UtilityFn = Callable[[th.Tensor, th.Tensor], th.Tensor]


class TradeoffCritic(nn.Module):
    """
    ``Q_r + w Q_u`` of a MOSAIC policy's two twin critics, read by SAC as one twin critic of the reward ``r + w u_hat``.

    Both critics are registered here, so an optimizer over :meth:`parameters` trains both and a Polyak update pairs
    each parameter with its target's (same order in the target view). The policy's own modules are unchanged: its
    SB3 zip is the same as without the view.

    :param reward_critic: the ``Q_r`` twin (SB3 ``ContinuousCritic``).
    :param utility_critic: the ``Q_u`` twin, the same number of critics.
    :param utility_weight: w, reward units per unit of u_hat.
    """

    def __init__(self, reward_critic: nn.Module, utility_critic: nn.Module, utility_weight: float) -> None:
        super().__init__()
        self.reward_critic = reward_critic
        self.utility_critic = utility_critic
        self.utility_weight = utility_weight
        self.optimizer: th.optim.Optimizer | None = None

    def forward(self, observations: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        """Each twin's ``Q_r + w Q_u``, shape (batch, 1) each."""
        pairs = zip(self.reward_critic(observations, actions), self.utility_critic(observations, actions))
        return tuple(q_r + self.utility_weight * q_u for q_r, q_u in pairs)


class ActorView(nn.Module):
    """
    A critic as SAC's actor sees it: each twin's ``Q(s, a)`` plus a term of the subclass's (:meth:`actor_term`) on the
    call whose actions carry a gradient, plain ``Q(s, a)`` everywhere else.

    ``SAC.train`` calls its critic on the replay actions (the critic's regression), on the next actions under
    ``no_grad`` (the target, through ``critic_target``) and on the actor's reparametrized actions, the only call whose
    actions carry a gradient: that call alone gets the term, so the critic still learns the plain return and only the
    actor's objective changes.

    :param critic: the twin critic SAC trains (SB3 ``ContinuousCritic`` or another view); its parameters are this
        module's, in the same order, so a Polyak update against the unwrapped target still pairs them.
    :param coef: the term's weight (0: plain ``Q``).
    """

    def __init__(self, critic: nn.Module, coef: float) -> None:
        super().__init__()
        self.critic = critic
        self.coef = coef

    @property
    def optimizer(self) -> th.optim.Optimizer:
        """The wrapped critic's optimizer (``SAC.train`` steps ``self.critic.optimizer``)."""
        return cast(th.optim.Optimizer, self.critic.optimizer)

    def actor_term(self, observations: th.Tensor, actions: th.Tensor, values: tuple[th.Tensor, ...]) -> th.Tensor:
        """What the actor's call adds to every twin, shape (batch, 1), given the twins' plain values."""
        raise NotImplementedError

    def forward(self, observations: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        """Each twin's value, shape (batch, 1) each; with :meth:`actor_term` added where ``actions`` carry a gradient."""
        values = tuple(self.critic(observations, actions))
        if not actions.requires_grad or self.coef <= 0.0:
            return values
        term = self.actor_term(observations, actions, values)
        return tuple(value + term for value in values)


class UncertaintyBrake(ActorView):
    """
    A critic as SAC's actor sees it when the online actor avoids what the world model is unsure of: each twin's
    ``Q(s, a) + c u_hat(s, a)`` at the actor's own actions, plain ``Q(s, a)`` everywhere else.

    An :class:`ActorView`: the critic still learns the plain return. u_hat is the current (online, retrained) model's
    one-step confidence, so the brake fades wherever real data teach the model; the offline critics cannot give that
    brake, measured to rank the saturated corners above the pool policies' actions
    (``benchmarks/results/switch/action-gradient.md``).

    :param critic: the twin critic SAC trains (SB3 ``ContinuousCritic`` or :class:`TradeoffCritic`); its parameters
        are this module's, in the same order, so a Polyak update against the unwrapped target still pairs them.
    :param utility_fn: u_hat of the current model, differentiable in the actions.
    :param coef: c, return units per unit of u_hat.
    """

    def __init__(self, critic: nn.Module, utility_fn: UtilityFn, coef: float) -> None:
        super().__init__(critic, coef)
        self.utility_fn = utility_fn

    def actor_term(self, observations: th.Tensor, actions: th.Tensor, values: tuple[th.Tensor, ...]) -> th.Tensor:
        """``c u_hat(s, a)``."""
        return self.coef * self.utility_fn(observations, actions)


class BehaviourAnchor(ActorView):
    """
    A critic as SAC's actor sees it when the online actor is held near its pool policy's behaviour: each twin's
    ``Q(s, a) - beta mean|Q| |a - mu_0(s)|^2`` at the actor's own actions, plain ``Q(s, a)`` everywhere else.

    TD3+BC's regularizer (Fujimoto and Gu, 2021) with its scale: the squared distance (policy-scaled actions, the box
    [-1, 1]) is weighed against the batch's mean ``|Q|``, so beta is the same number for any reward scale; TD3+BC's
    alpha = 2.5 is beta = 0.4. mu_0 is the pool policy's deterministic action, the distance taken at the actor's
    sampled (reparametrized) action. An :class:`ActorView`, so the critic still learns the plain return. Unlike the
    weight anchor (:meth:`HierarchicalSAC.anchor`), the pull is on what the policy does, not on its parameters.

    :param critic: the twin critic SAC trains; its parameters are this module's, in the same order.
    :param reference_fn: mu_0, observations (batch, obs_dim) to policy-scaled actions (batch, action_dim), no gradient.
    :param coef: beta, dimensionless (the current value: :class:`HierarchicalSAC` lowers it over ``anchor_steps``).
    """

    def __init__(self, critic: nn.Module, reference_fn: Callable[[th.Tensor], th.Tensor], coef: float) -> None:
        super().__init__(critic, coef)
        self.reference_fn = reference_fn

    def actor_term(self, observations: th.Tensor, actions: th.Tensor, values: tuple[th.Tensor, ...]) -> th.Tensor:
        """``-beta mean|min Q| |a - mu_0(s)|^2``, the scale held fixed (no gradient through it)."""
        scale = th.cat(values, dim=1).min(dim=1).values.abs().mean().detach()
        distance = ((actions - self.reference_fn(observations)) ** 2).sum(dim=1, keepdim=True)
        return -self.coef * scale * distance


class ConservativePenalty:
    """
    CQL(H)'s penalty (Kumar et al., 2020) on a critic SAC trains, added to its TD loss as a step pre-hook of its
    optimizer: before each critic step the gradient of

        ``coef * sum over twins of (E_s[log mean_a exp(Q(s, a) - log p(a))] - E_(s,a)[Q(s, a)])``

    joins the TD loss's. s and a are a fresh batch of ``n_states`` transitions from the replay buffer (D_E and D_M
    mixed, as SAC's batches); the log-mean-exp is over ``n_actions`` actions drawn from the uniform box and
    ``n_actions`` from the arm's current policy, each weighted by its density p. It lowers the critic wherever no
    batch holds the action and raises it at the batch's own: at the switch every batch holds only the pool policy's
    actions, and a plain critic extrapolates off them to the action box's corners, which the actor then climbs
    (``benchmarks/results/switch/action-gradient.md``).

    :param critic: the twin critic SAC trains (its ``optimizer`` is stepped by ``SAC.train``); called here on actions
        without a gradient, so a critic view returns its plain values.
    :param actor: the arm's SB3 actor (``action_log_prob``), read without a gradient.
    :param sample: draws a replay batch of the given size (observations and policy-scaled actions in [-1, 1]).
    :param coef: the penalty's weight (0: none); changed between steps to decay it.
    :param n_actions: actions drawn per state from each of the two proposals.
    :param n_states: states per penalty batch.
    """

    def __init__(
        self,
        critic: nn.Module,
        actor: Actor,
        sample: Callable[[int], Any],
        coef: float,
        n_actions: int = 10,
        n_states: int = 64,
    ) -> None:
        self.critic, self.actor, self.sample = critic, actor, sample
        #: The optimizer ``SAC.train`` steps for this critic, the one to hook.
        self.optimizer = cast(th.optim.Optimizer, critic.optimizer)
        self.coef, self.n_actions, self.n_states = coef, n_actions, n_states
        #: The penalty (without ``coef``) at the last step, for the logger.
        self.last_value = float("nan")

    def penalty(self) -> th.Tensor:
        """The penalty on a fresh batch, summed over the twins, a scalar with a gradient in the critic's parameters."""
        batch = self.sample(self.n_states)
        observations, action_dim = batch.observations, batch.actions.shape[1]
        repeated = observations.repeat_interleave(self.n_actions, dim=0)
        with th.no_grad():
            uniform = th.empty(len(repeated), action_dim, device=repeated.device).uniform_(-1.0, 1.0)
            on_policy, log_prob = self.actor.action_log_prob(repeated)
        # The uniform density on [-1, 1]^d is 2^-d; the policy's is its own log-probability.
        uniform_log_density = -action_dim * float(np.log(2.0))
        values = zip(
            self.critic(repeated, uniform), self.critic(repeated, on_policy), self.critic(observations, batch.actions)
        )
        total = th.zeros((), device=observations.device)
        for q_uniform, q_policy, q_data in values:
            weighted = th.cat(
                [
                    q_uniform.view(-1, self.n_actions) - uniform_log_density,
                    (q_policy.view(-1) - log_prob).view(-1, self.n_actions),
                ],
                dim=1,
            )
            log_mean_exp = th.logsumexp(weighted, dim=1) - float(np.log(2 * self.n_actions))
            total = total + log_mean_exp.mean() - q_data.mean()
        return total

    def __call__(self, optimizer: th.optim.Optimizer, args: Any, kwargs: Any) -> None:
        """The optimizer's step pre-hook: add the penalty's gradient to the TD loss's already there."""
        if self.coef <= 0.0:
            return
        value = self.penalty()
        (self.coef * value).backward()
        self.last_value = float(value.detach())


class HeldChoice:
    """
    The bandit's choice held for ``horizon`` real steps, or to the episode's end if that comes first; the bandit's
    reward for it is the discounted return of those steps, ``sum_{i < n} gamma^i r_{t+i}``. Horizon 1 is Alg. 1 as
    written: a choice per step (line 23), rewarded with the step's own reward (line 25).

    Why hold it: on a terminating task the step's own reward rates a policy that speeds up before it falls above one
    that stays up (Hopper: forward speed before a fall). A return after a per-step choice cannot repair that, since
    it is mostly the next steps' choices' doing: measured with frozen pool policies as arms, the bandit then kept them
    on one seed of three (``benchmarks/results/switch/pool-arms``). Held for H steps, a choice is credited with what
    its own arm did.

    :param horizon: real steps per choice, >= 1.
    :param gamma: discount of the rewards within a choice, in (0, 1].
    """

    def __init__(self, horizon: int, gamma: float) -> None:
        if horizon < 1:
            raise ValueError(f"bandit_horizon counts real steps, >= 1: got {horizon}")
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {gamma}")
        self.horizon, self.gamma = horizon, gamma
        #: The held arm (None: the next step chooses) and the context it was chosen in.
        self.arm: int | None = None
        self.context = np.zeros(0)
        self._return, self._weight, self._steps = 0.0, 1.0, 0

    def hold(self, arm: int, context: np.ndarray) -> None:
        """Start holding ``arm``, chosen at ``context``."""
        self.arm, self.context = arm, context
        self._return, self._weight, self._steps = 0.0, 1.0, 0

    def add(self, reward: float, episode_end: bool) -> tuple[int, np.ndarray, float] | None:
        """
        Add the held arm's reward for one real step.

        :return: (arm, context, discounted return) once the choice is over (then nothing is held), else None.
        """
        if self.arm is None:
            raise RuntimeError("add() before hold(): no choice is held")
        self._return += self._weight * reward
        self._weight *= self.gamma
        self._steps += 1
        if self._steps < self.horizon and not episode_end:
            return None
        finished = (self.arm, self.context, self._return)
        self.arm = None
        return finished


class EpisodeStart:
    """
    The return of each measured episode's first ``horizon`` real steps (or up to its end, if sooner), undiscounted,
    credited to the arm that acted its first step: what a deployed policy earns, as the top-K selection measures it.

    With ``test_every`` n >= 1 only every n-th episode is measured (the first, the (n + 1)-th, ...), and it is a
    deployment test: the arm that begins it acts alone and deterministically through the measured steps
    (:attr:`tested_arm`), as the top-K selection's rollouts measured the kept pool policies. Why: an exploring copy
    earns less per episode than the same copy deployed, so judged on its training episodes it stays undeployed
    (measured at ``mini``, Hopper random: exploring, a copy earned 574-594 per episode, under its kept policy's
    deterministic 618, while the deterministic copy improved; ``benchmarks/results/mini-ablation-anchor``).

    :param horizon: steps counted from each episode's start, >= 1.
    :param test_every: 0: every episode is measured, as it was acted; n >= 1: every n-th, as a deployment test.
    """

    def __init__(self, horizon: int, test_every: int = 0) -> None:
        if isinstance(test_every, bool) or not isinstance(test_every, int | np.integer) or test_every < 0:
            raise ValueError(f"test_every counts episodes, >= 0 (0: every episode as acted): got {test_every!r}")
        self.choice = HeldChoice(horizon, 1.0)
        self.test_every = int(test_every)
        #: Whether the next step starts an episode (SB3's ``learn`` starts from a reset env), and episodes begun.
        self.begins = True
        self.episodes = 0

    @property
    def tested_arm(self) -> int | None:
        """The arm under a deployment test, while its measured steps last; else None."""
        return self.choice.arm if self.test_every > 0 else None

    def begin(self, arm: int, context: np.ndarray) -> None:
        """Before each real step, the arm about to act in ``context``: an episode's first step may start measuring."""
        if not self.begins:
            return
        if self.test_every == 0 or self.episodes % self.test_every == 0:
            self.choice.hold(arm, context)
        self.episodes += 1
        self.begins = False

    def add(self, reward: float, episode_end: bool) -> tuple[int, float] | None:
        """
        The reward of the step :meth:`begin` announced.

        :return: (the arm that began the episode, its return so far) once ``horizon`` steps or the episode are over,
            else None; None throughout an episode that is not measured.
        """
        measured = self.choice.add(reward, episode_end) if self.choice.arm is not None else None
        self.begins = episode_end
        return None if measured is None else (measured[0], measured[2])


def held_choice_returns(
    observations: Sequence[np.ndarray], rewards: Sequence[float], dones: Sequence[bool], horizon: int, gamma: float
) -> list[tuple[np.ndarray, float]]:
    """
    One trajectory of a single policy cut into the choices a :class:`HeldChoice` of ``horizon`` steps would make
    along it: (context, discounted return) per finished choice; a last one the trajectory stops inside is dropped.

    :param observations: the states the steps were taken in, (obs_dim,) each.
    :param rewards: the steps' rewards.
    :param dones: whether each step ended the episode.
    """
    choice, finished = HeldChoice(horizon, gamma), []
    for observation, reward, done in zip(observations, rewards, dones, strict=True):
        if choice.arm is None:
            choice.hold(0, observation)  # one policy: the arm's index is not read
        result = choice.add(reward, done)
        if result is not None:
            finished.append((result[1], result[2]))
    return finished


@dataclass
class Arm:
    """
    One pool policy being fine-tuned: its networks (actor, critic pair), its own SAC temperature and, when SAC trains
    another view than the policy's own critic, that view (``Q_r + w Q_u`` when the arm keeps its offline trade-off,
    with its target view and the reward bonus ``w u_hat`` added to every batch; wrapped in the uncertainty brake).
    """

    policy: BasePolicy
    log_ent_coef: th.Tensor
    ent_coef_optimizer: th.optim.Adam
    critic: nn.Module | None = None
    critic_target: TradeoffCritic | None = None
    reward_bonus: UtilityFn | None = None
    #: The actor's parameters at the switch (what :meth:`HierarchicalSAC.anchor` pulls it back toward).
    offline_actor: list[th.Tensor] | None = None
    #: The critic view that holds the actor near the pool policy's actions (``behaviour_anchor > 0``).
    behaviour_anchor: BehaviourAnchor | None = None
    #: CQL's penalty on the critic SAC trains (``conservative_coef > 0``).
    conservative: ConservativePenalty | None = None
    #: A pool policy kept as it was at the switch: the index of its fine-tuned copy, which trains when this arm acts.
    copy_of: int | None = None


class HierarchicalSAC(SAC):
    """
    SAC over a set of arms, driven by a contextual bandit: :meth:`learn` is Algorithm 1's online loop.

    Each arm keeps its actor, its critic pair (the offline ``Q_r`` critic of a MOSAIC policy is the warm start of the
    online critic) with their optimizers, and its own entropy temperature; :meth:`select_arm` makes one arm the policy
    SB3 acts with and trains. All arms share the replay buffer, so every real transition serves every arm. The
    optimizers start with empty Adam moments: the offline ones were measured on another objective (MOSAIC's actor
    sees ``Q_r`` divided by the reward range), and carried over they would scale the first online steps by that ratio.

    ``save`` (SB3's) writes the active arm only; :meth:`sb3_hip3.HiP3.save` keeps every arm.

    :param arm_models: the SB3 models whose policies become the arms (MOSAIC snapshots from the pool, or SACs).
    :param env: the online env (one env: the bandit decides per step).
    :param bandit: any :class:`~sb3_hip3.common.bandits.BaseBandit` with one arm per policy.
    :param dyna: the model side (D_M, the ensemble's retraining and rollouts); its ``action_fn`` decides who acts in
        the rollouts. Called by :meth:`learn`, not passed as a callback.
    :param ent_coef_init: initial temperature of each arm; ``None`` takes a MOSAIC arm's learned alpha, rescaled from
        its reward-range units back to reward units.
    :param max_ent_coef: upper bound on every arm's temperature (Table 6: 1.0), the initial one included; ``None``:
        unbounded.
    :param utility_fn: u_hat(s, a) of the current world model, differentiable in the actions; needed by
        ``tradeoff`` and ``uncertainty_brake``.
    :param tradeoff: every arm that has a ``Q_u`` critic (a MOSAIC policy) keeps its offline trade-off online: SAC
        trains ``Q_r + w Q_u`` on the reward ``r + w u_hat``, w its :meth:`~sb3_hip3.mosaic.MOSAIC.utility_weight`.
        ``False`` (default): every arm is plain SAC on the reward (Alg. 1 line 27 as written).
    :param utility_bonus: with ``tradeoff``, whether the sampled rewards get ``w u_hat`` (default); ``False``: the
        ``Q_r + w Q_u`` critic learns the reward alone, its offline pessimism fading through the bootstrap.
    :param uncertainty_brake: c >= 0: every arm's actor climbs ``Q + c u_hat`` (:class:`UncertaintyBrake`), the
        critic unchanged; 0 (default, Alg. 1): no brake.
    :param anchor_coef: b_0: after each update, the trained arm's actor weights move the fraction b_t of the way back
        to their values at the switch (``theta <- theta + b_t (theta_0 - theta)``, weight decay toward the pool
        policy); 0 (default, Alg. 1): no anchor.
    :param behaviour_anchor: beta_0 >= 0: every arm's actor climbs ``Q - beta_t mean|Q| |a - mu_0(s)|^2``, mu_0 its
        pool policy (:class:`BehaviourAnchor`); 0 (default, Alg. 1): none.
    :param conservative_coef: c_0 >= 0: every arm's critic loss gets CQL's penalty with weight c_t
        (:class:`ConservativePenalty`), so the critic does not value the actions no batch holds above those it
        does; 0 (default, Alg. 1): plain SAC.
    :param anchor_steps: b_t, beta_t and c_t fall linearly from b_0, beta_0 and c_0 to 0 over this many real steps
        after the switch; ``None``: constant.
    :param frozen_models: pool policies kept as they are, as the first bandit arms: arm k < ``len(frozen_models)``
        acts with ``frozen_models[k]``'s policy and never trains, and the step it acts trains arm
        ``len(frozen_models) + k``, its fine-tuned copy (so ``frozen_models[k]`` is ``arm_models[k]`` at the switch).
        Policy expansion (PEX; Zhang et al., 2023): the pool policy stays available while its copy learns; which of
        the two acts is the bandit's choice (HiP3's :class:`~sb3_hip3.common.bandits.PolicyExpansionBandit` acts with
        the copies). A kept policy acts with its deterministic action. Empty (default, Alg. 1): every arm trains.
    :param bandit_horizon: H >= 1: the bandit chooses every H real steps (and at each episode's start), the arm it
        chose acts for those steps and its reward is their discounted return (:class:`HeldChoice`); 1 (default, Alg. 1
        lines 23 and 25): a choice per step, rewarded with the step's reward.
    :param episode_horizon: with a :class:`~sb3_hip3.common.bandits.PolicyExpansionBandit`, each real episode's
        return over its first ``episode_horizon`` steps (or to its end) is recorded for the arm that acted its first
        step (:meth:`~sb3_hip3.common.bandits.PolicyExpansionBandit.record_return`); ``None``: none recorded.
    :param deployment_test_every: with ``episode_horizon``, n >= 1: only every n-th real episode is recorded, and it is
        a deployment test (:class:`EpisodeStart`): the copy that begins it acts alone with its deterministic action
        for its first ``episode_horizon`` steps, which still count in the budget, are stored and train it, so its
        return is measured as the kept policy's; 0 (default): every episode is recorded as it was acted.
    :param kwargs: SAC's arguments (learning rate, batch size, gradient_steps, replay buffer class ...); the loop
        trains after every real step, so ``train_freq`` is one step and ``learning_starts`` 0.
    """

    def __init__(
        self,
        arm_models: Sequence[Any],
        env: GymEnv,
        bandit: BaseBandit,
        dyna: DynaCallback,
        ent_coef_init: float | None = None,
        max_ent_coef: float | None = None,
        utility_fn: UtilityFn | None = None,
        tradeoff: bool = False,
        utility_bonus: bool = True,
        uncertainty_brake: float = 0.0,
        anchor_coef: float = 0.0,
        behaviour_anchor: float = 0.0,
        conservative_coef: float = 0.0,
        anchor_steps: int | None = None,
        frozen_models: Sequence[Any] = (),
        bandit_horizon: int = 1,
        episode_horizon: int | None = None,
        deployment_test_every: int = 0,
        **kwargs: Any,
    ) -> None:
        if uncertainty_brake < 0.0:
            raise ValueError(f"uncertainty_brake is a weight on u_hat, >= 0: got {uncertainty_brake}")
        if ((tradeoff and utility_bonus) or uncertainty_brake > 0.0) and utility_fn is None:
            raise ValueError("tradeoff and uncertainty_brake read u_hat: they need a utility_fn")
        if not 0.0 <= anchor_coef <= 1.0:
            raise ValueError(f"anchor_coef is a fraction of the way back to the switch, in [0, 1]: got {anchor_coef}")
        if behaviour_anchor < 0.0:
            raise ValueError(f"behaviour_anchor is a weight on the squared action distance, >= 0: got {behaviour_anchor}")
        if conservative_coef < 0.0:
            raise ValueError(f"conservative_coef is the weight of CQL's penalty, >= 0: got {conservative_coef}")
        if anchor_steps is not None and anchor_steps <= 0:
            raise ValueError(f"anchor_steps must be positive (or None: a constant anchor), got {anchor_steps}")
        if len(arm_models) == 0:
            raise ValueError("HierarchicalSAC needs at least one arm")
        if len(frozen_models) > len(arm_models):
            raise ValueError(f"{len(frozen_models)} frozen policies for {len(arm_models)} arms: each needs a fine-tuned copy")
        if episode_horizon is not None and not isinstance(bandit, PolicyExpansionBandit):
            raise ValueError("episode_horizon records episode returns for a PolicyExpansionBandit's sides: got another bandit")
        if deployment_test_every and episode_horizon is None:
            raise ValueError("deployment_test_every tests the episodes episode_horizon records: set episode_horizon")
        if bandit.n_arms != len(arm_models) + len(frozen_models):
            raise ValueError(f"The bandit has {bandit.n_arms} arms for {len(arm_models) + len(frozen_models)} policies")
        first = arm_models[0]
        kwargs.setdefault("policy_kwargs", first.policy_kwargs)

        def first_arms_policy(*args: Any, **policy_kwargs: Any) -> BasePolicy:
            # SAC's _setup_model builds its policy from this: the first arm's own, so no network is initialized that
            # no arm uses (which would also move the global RNG).
            return cast(BasePolicy, first.policy)

        super().__init__(first_arms_policy, env, train_freq=1, learning_starts=0, **kwargs)  # type: ignore[arg-type]
        self.policy_class = type(first.policy)
        if self.n_envs != 1:
            raise ValueError(f"The bandit picks one policy per real step: the online env must be one env, got {self.n_envs}")
        if tradeoff and utility_bonus and not isinstance(self.replay_buffer, MixedReplayBuffer):
            raise ValueError("tradeoff adds w u_hat to the sampled rewards: it needs replay_buffer_class=MixedReplayBuffer")
        self.max_ent_coef = max_ent_coef
        self.utility_fn = utility_fn
        self.tradeoff, self.utility_bonus, self.uncertainty_brake = tradeoff, utility_bonus, uncertainty_brake
        self.anchor_coef, self.behaviour_anchor, self.anchor_steps = anchor_coef, behaviour_anchor, anchor_steps
        self.conservative_coef = conservative_coef
        self.bandit = bandit
        self.dyna = dyna
        trained = [self._make_arm(model, ent_coef_init) for model in arm_models]
        n_frozen = len(frozen_models)
        self.arms = [self._make_frozen_arm(model, trained[k], n_frozen + k) for k, model in enumerate(frozen_models)]
        self.arms += trained
        self.choice = HeldChoice(bandit_horizon, self.gamma)
        self.episode_start = None if episode_horizon is None else EpisodeStart(episode_horizon, deployment_test_every)
        #: Deployment tests finished (:class:`EpisodeStart`).
        self.deployment_tests = 0
        #: Gradient updates each arm has received (line 27 trains only the arm that acted).
        self.arm_updates = np.zeros(len(self.arms), dtype=np.int64)
        #: Real steps each arm acted (a kept pool policy's updates go to its copy: this says who acted).
        self.arm_steps = np.zeros(len(self.arms), dtype=np.int64)
        #: The bandit's probabilities over arms at every step (T, K) and the arm chosen (T,): Fig. 6/12's heat map.
        self.probabilities: list[np.ndarray] = []
        self.chosen_arms: list[int] = []
        self.active_arm = 0
        self.select_arm(0)

    def learn(  # type: ignore[override]
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "HiP3",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> "HierarchicalSAC":
        """
        Algorithm 1, lines 17-27, for ``total_timesteps`` real steps.

        :param callback: SB3 callbacks, called after every real step (evaluations, user callbacks).
        """
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        assert self.replay_buffer is not None and self.env is not None and isinstance(self.train_freq, TrainFreq)
        self.dyna.init_callback(self)
        # Lines 20-21 at t = 0: the offline model (line 19 needs no D_E fit yet) fills D_M from the top-K steps.
        self.dyna.initial_rollout()
        callback.on_training_start(locals(), globals())
        with self._critic_penalties():
            while self.num_timesteps < total_timesteps:
                t = self.num_timesteps + 1
                self.dyna.real_step(t)  # lines 18-21
                state = np.asarray(self._last_obs, dtype=np.float32)[0]
                self.probabilities.append(self.bandit.probabilities(state))  # line 22
                arm = self.choice.arm
                if arm is None:
                    # A deployment test keeps the arm that began its episode (not in Alg. 1; off by default).
                    tested = None if self.episode_start is None else self.episode_start.tested_arm
                    arm = self.bandit.select(state) if tested is None else tested  # line 23
                    self.choice.hold(arm, state)
                if self.episode_start is not None:
                    self.episode_start.begin(arm, state)
                self.chosen_arms.append(arm)
                self.select_arm(arm)
                trained = self.trained_arm(arm)
                self._decay_regularizers(trained, t)  # not in Alg. 1 (0 by default)
                # Lines 24 and 26: the chosen arm acts for one real step and the transition is stored in D_E.
                rollout = self.collect_rollouts(
                    self.env, callback=callback, train_freq=self.train_freq, replay_buffer=self.replay_buffer,
                    learning_starts=0, log_interval=log_interval,
                )  # fmt: skip
                if not rollout.continue_training:
                    break
                index = (self.replay_buffer.pos - 1) % self.replay_buffer.buffer_size
                reward, episode_end = float(self.replay_buffer.rewards[index, 0]), bool(self.replay_buffer.dones[index, 0])
                finished = self.choice.add(reward, episode_end)
                if finished is not None:
                    self.bandit.update(*finished)  # line 25
                measured = None if self.episode_start is None else self.episode_start.add(reward, episode_end)
                if measured is not None:
                    assert isinstance(self.bandit, PolicyExpansionBandit)
                    self.bandit.record_return(*measured)
                    if self.episode_start is not None and self.episode_start.test_every > 0:
                        self.deployment_tests += 1
                        self.logger.record("bandit/deployment_tests", self.deployment_tests)
                        self.logger.record("bandit/deployment_test_return", measured[1])
                if trained != arm:
                    self.select_arm(trained)
                self.train(gradient_steps=self.gradient_steps, batch_size=self.batch_size)  # line 27
                self.anchor(trained, t)  # not in Alg. 1 (b = 0 by default): holds the pool policy through the first updates
                self.arm_updates[trained] += self.gradient_steps
                self.arm_steps[arm] += 1
                conservative = self.arms[trained].conservative
                if conservative is not None and conservative.coef > 0.0:
                    self.logger.record("train/conservative_penalty", conservative.last_value)
                self.logger.record("bandit/arm", arm)
                for k, (updates, steps) in enumerate(zip(self.arm_updates.tolist(), self.arm_steps.tolist())):
                    self.logger.record(f"bandit/updates_arm{k}", updates)
                    self.logger.record(f"bandit/steps_arm{k}", steps)
        callback.on_training_end()
        return self

    @contextlib.contextmanager
    def _critic_penalties(self) -> Iterator[None]:
        """Every arm's :class:`ConservativePenalty` hooked on its critic's optimizer while the block runs."""
        # For one learn() only: the optimizers belong to the pool's policies, which outlive the learner.
        hooks = [
            arm.conservative.optimizer.register_step_pre_hook(arm.conservative)
            for arm in self.arms
            if arm.conservative is not None
        ]
        try:
            yield
        finally:
            for hook in hooks:
                hook.remove()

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
        offline_actor = [p.detach().clone() for p in policy.actor.parameters()] if self.anchor_coef > 0 else None
        arm = Arm(policy, log_ent_coef, optimizer, offline_actor=offline_actor)
        utility_fn = self.utility_fn
        if self.tradeoff and hasattr(policy, "critic_u"):
            weight = float(model.utility_weight())
            critic = TradeoffCritic(policy.critic, policy.critic_u, weight)
            critic.optimizer = policy.optimizer_class(critic.parameters(), lr=self.lr_schedule(1), **policy.optimizer_kwargs)
            arm.critic = critic
            arm.critic_target = TradeoffCritic(policy.critic_target, policy.critic_u_target, weight)
            if self.utility_bonus:
                assert utility_fn is not None

                @th.no_grad()
                def bonus(observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
                    return weight * utility_fn(observations, actions)

                arm.reward_bonus = bonus
        if self.uncertainty_brake > 0.0:
            assert utility_fn is not None
            arm.critic = UncertaintyBrake(arm.critic or policy.critic, utility_fn, self.uncertainty_brake)
        if self.behaviour_anchor > 0.0:
            reference = copy.deepcopy(policy.actor).requires_grad_(False)

            @th.no_grad()
            def reference_fn(observations: th.Tensor) -> th.Tensor:
                return reference(observations, deterministic=True)

            arm.behaviour_anchor = BehaviourAnchor(arm.critic or policy.critic, reference_fn, self.behaviour_anchor)
            arm.critic = arm.behaviour_anchor
        if self.conservative_coef > 0.0:
            trained = arm.critic or policy.critic
            arm.conservative = ConservativePenalty(trained, policy.actor, self._sample_replay, self.conservative_coef)
        return arm

    def _make_frozen_arm(self, model: Any, twin: Arm, twin_index: int) -> Arm:
        """A pool policy that acts and never trains; its temperature is its copy's (read by nothing while it acts)."""
        policy = model.policy.to(self.device).requires_grad_(False)
        return Arm(policy, twin.log_ent_coef, twin.ent_coef_optimizer, copy_of=twin_index)

    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        SAC's action for the acting arm; a kept pool policy, and a copy under a deployment test, act with their
        deterministic action, as the pool scored it.
        """
        tested = self.episode_start is not None and self.episode_start.tested_arm is not None
        if self.arms[self.active_arm].copy_of is None and not tested:
            return super()._sample_action(learning_starts, action_noise, n_envs)
        action, _ = self.predict(self._last_obs, deterministic=True)  # type: ignore[arg-type]
        return action, self.policy.scale_action(action)

    def trained_arm(self, arm: int) -> int:
        """The arm line 27 trains after arm ``arm`` acted: itself, or a frozen pool policy's fine-tuned copy."""
        copy_of = self.arms[arm].copy_of
        return arm if copy_of is None else copy_of

    def _sample_replay(self, batch_size: int) -> Any:
        """A batch of the shared replay buffer (D_E and D_M mixed, as SAC's own)."""
        assert self.replay_buffer is not None
        return self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)

    def _decay_regularizers(self, arm: int, t: int) -> None:
        """Arm ``arm``'s behaviour anchor and conservative penalty at their weights for real step t."""
        state = self.arms[arm]
        if state.behaviour_anchor is not None:
            state.behaviour_anchor.coef = self.behaviour_anchor * self.anchor_decay(t)
        if state.conservative is not None:
            state.conservative.coef = self.conservative_coef * self.anchor_decay(t)

    def anchor_decay(self, t: int) -> float:
        """The anchors' share of their initial strength after real step t: 1 falling linearly to 0 over anchor_steps."""
        return 1.0 if self.anchor_steps is None else max(0.0, 1.0 - t / self.anchor_steps)

    def anchor_fraction(self, t: int) -> float:
        """b_t, the fraction of the way back to the switch an arm's actor moves after its update at real step t."""
        return self.anchor_coef * self.anchor_decay(t)

    @th.no_grad()
    def anchor(self, arm: int, t: int) -> None:
        """Pull arm ``arm``'s actor weights the fraction b_t back toward their values at the switch."""
        fraction = self.anchor_fraction(t)
        offline = self.arms[arm].offline_actor
        if fraction <= 0.0 or offline is None:
            return
        actor = cast(nn.Module, self.arms[arm].policy.actor)
        for parameter, start in zip(actor.parameters(), offline):
            parameter.lerp_(start, fraction)

    def _create_aliases(self) -> None:
        super()._create_aliases()
        arms = getattr(self, "arms", None)
        # SAC.train reads self.critic / critic_target: the active arm's views of its critics, where it has them.
        if arms and arms[self.active_arm].critic is not None:
            self.critic = arms[self.active_arm].critic  # type: ignore[assignment]
        if arms and arms[self.active_arm].critic_target is not None:
            self.critic_target = arms[self.active_arm].critic_target  # type: ignore[assignment]

    def select_arm(self, arm: int) -> None:
        """Make arm ``arm`` the policy that acts at the next step and that the next ``train`` updates."""
        state = self.arms[arm]
        self.active_arm = arm
        self.policy = state.policy  # type: ignore[assignment]
        self._create_aliases()
        self.log_ent_coef = state.log_ent_coef
        self.ent_coef_optimizer = state.ent_coef_optimizer
        if isinstance(self.replay_buffer, MixedReplayBuffer):
            self.replay_buffer.reward_bonus = state.reward_bonus
        self.batch_norm_stats = get_parameters_by_name(self.critic, ["running_"])
        self.batch_norm_stats_target = get_parameters_by_name(self.critic_target, ["running_"])
