"""MOSAIC: Multi-Objective Soft Actor-CritIC (HiP3 Algorithm 2), SB3's SAC with two objectives and a constraint."""

from collections.abc import Sequence
from typing import Any, ClassVar, TypeVar, cast

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import get_parameters_by_name
from stable_baselines3.sac import SAC
from torch import nn
from torch.nn import functional as F

from sb3_hip3.common.mgda import min_norm_weights_from_gram
from sb3_hip3.common.temperature import (
    cap_entropy_coefficient,
    checked_temperature_learning_rate,
    fix_temperature_learning_rate,
)
from sb3_hip3.common.wrappers import VecCastObservation, same_box_but_dtype
from sb3_hip3.mosaic.buffers import MultiObjectiveReplayBuffer, MultiObjectiveReplayBufferSamples
from sb3_hip3.mosaic.objectives import ObjectiveScale
from sb3_hip3.mosaic.policies import MlpPolicy, MOSAICPolicy

SelfMOSAIC = TypeVar("SelfMOSAIC", bound="MOSAIC")

#: Transitions of the replay buffer sampled to estimate the objective scale.
SCALE_SAMPLE_SIZE = 10_000
#: The estimate is refreshed when the buffer has doubled, and at least every this many rows once it is large.
SCALE_REFRESH_ROWS = 10_000

#: Stage codes logged as ``train/stage``: its mean over a log interval is the fraction of ascent steps.
CORRECTION, ASCENT = 0, 1
#: Where the ascent stage measures the objectives' gradients for MGDA's Gram matrix (see ``MOSAIC``'s ascent_gram).
ASCENT_GRAMS = ("parameters", "actions")
#: How large the ascent stage's step on the objectives is (see ``MOSAIC``'s ascent_scale).
ASCENT_SCALES = ("mgda", "unit")

#: ``cos(10 deg)``: the default target region is a cone of +-10 degrees around the reference vector.
DEFAULT_CONSTRAINT_THRESHOLD = float(np.cos(np.deg2rad(10.0)))

SIMILARITIES = ("cosine", "kl")

#: psi when none is given, per similarity scale: the +-10 degree cone for the cosine, P3's -1e-3 for its KL scale
#: (which is <= 0, so a positive psi could never be met).
DEFAULT_CONSTRAINT_THRESHOLDS = {"cosine": DEFAULT_CONSTRAINT_THRESHOLD, "kl": -1e-3}


def alignment(objectives: th.Tensor, reference_vector: th.Tensor, similarity: str = "cosine") -> th.Tensor:
    """
    Psi(J, v): how well the normalized objective vector points along the reference vector (differentiable in J).

    :param objectives: normalized objectives ``(J_r, J_u)``, shape (2,).
    :param reference_vector: v, shape (2,), positive components.
    :param similarity: ``"cosine"``: ``cos(J, v)`` in [-1, 1], 1 when aligned (the paper's Section 4.1).
        ``"kl"``: P3's ``-KL(p || uniform)`` with ``p = (J / v) / sum(J / v)``, in [-log 2, 0], 0 when aligned.
    :return: scalar tensor.
    """
    if similarity == "cosine":
        return F.cosine_similarity(objectives, reference_vector, dim=0, eps=1e-8)
    ratio = th.clamp(objectives / reference_vector, min=1e-8)
    p = ratio / ratio.sum()
    return -(p * th.log(p * p.numel())).sum()


def correction_weights(objectives: np.ndarray, reference_vector: np.ndarray) -> np.ndarray:
    """
    Algorithm 2, lines 13-16: ascend the objective that is behind the reference direction.

    :param objectives: normalized ``(J_r, J_u)``.
    :param reference_vector: ``(v1, v2)``.
    :return: weights on ``(grad J_r, grad J_u)``: (1, 0) when ``J_r / J_u < v1 / v2``, else (0, 1).
    """
    j_r, j_u = objectives
    v1, v2 = reference_vector
    # J_r / J_u < v1 / v2 without dividing by a J that may be 0.
    return np.array([1.0, 0.0]) if j_r * v2 < j_u * v1 else np.array([0.0, 1.0])


def ascent_weights(gram: np.ndarray, psi_gradient: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    Algorithm 2, lines 18-19: MGDA over ``(J_r, J_u, Psi)`` with grad Psi from the chain rule.

    Psi depends on the policy only through J, so ``grad Psi = a grad J_r + b grad J_u`` with ``(a, b) = dPsi/dJ``:
    the 3x3 Gram matrix of the three gradients follows from the 2x2 one of ``(grad J_r, grad J_u)``.

    :param gram: (2, 2) Gram matrix of the flattened actor gradients of J_r and J_u.
    :param psi_gradient: ``(a, b) = dPsi / d(J_r, J_u)``.
    :return: ``beta`` (3,) on ``(J_r, J_u, Psi)`` from Frank-Wolfe (Eq. 5), and the equivalent weights (2,) on
        ``(grad J_r, grad J_u)``: ``(beta_r + beta_psi a, beta_u + beta_psi b)``.
    """
    chain = np.array([[1.0, 0.0], [0.0, 1.0], [psi_gradient[0], psi_gradient[1]]])
    beta = min_norm_weights_from_gram(chain @ gram @ chain.T)
    return beta, beta @ chain


@th.no_grad()
def polyak_update(parameters: Sequence[th.Tensor], target_parameters: Sequence[th.Tensor], tau: float) -> None:
    """
    SB3's ``polyak_update`` (``target <- (1 - tau) target + tau parameter``, the same two operations in the same
    order, so bit for bit its result) as two ``torch._foreach`` calls over all tensors instead of two calls per tensor.

    :param parameters: the online network's tensors.
    :param target_parameters: the target network's tensors, in the same order and shapes.
    :param tau: the step toward the online network, in [0, 1].
    """
    parameters, target_parameters = list(parameters), list(target_parameters)
    if len(parameters) != len(target_parameters):
        raise ValueError(f"{len(parameters)} parameters for {len(target_parameters)} target parameters")
    if parameters:
        th._foreach_mul_(target_parameters, 1.0 - tau)
        th._foreach_add_(target_parameters, parameters, alpha=tau)


def _check_objective_settings(
    reward_bounds: tuple[float, float] | None,
    utility_bounds: tuple[float, float] | None,
    horizon: float | None,
    initial_q: tuple[float, float] | None,
) -> None:
    """A clear error for an objective scale or a critic start MOSAIC cannot use."""
    for name, bounds in (("reward_bounds", reward_bounds), ("utility_bounds", utility_bounds)):
        if bounds is not None and not (len(bounds) == 2 and bounds[0] <= bounds[1]):
            raise ValueError(f"{name} must be (lo, hi) with lo <= hi, got {bounds!r}")
    if horizon is not None and not horizon >= 1.0:
        raise ValueError(f"horizon must be a number of steps >= 1, got {horizon!r}")
    if initial_q is not None and not (len(initial_q) == 2 and np.all(np.isfinite(np.asarray(initial_q, dtype=float)))):
        raise ValueError(f"initial_q must be two finite numbers (Q_r, Q_u), got {initial_q!r}")


class _SpacesOnlyEnv(gym.Env):
    """An env that only carries spaces: what SB3 needs to build a model that is saved, not trained."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space) -> None:
        self.observation_space = observation_space
        self.action_space = action_space


class MOSAIC(SAC):
    """
    Multi-Objective Soft Actor-CritIC (HiP3, Algorithm 2): SAC that maximises the pair
    ``J = (J_r, J_u)`` of discounted returns of the model reward r_hat and of ``u_hat = exp(-u / kappa)``,
    under the constraint ``Psi(J, v) >= psi`` that J points along a reference vector v.

    Each gradient step (``train``) does, in order:

    1. SAC's entropy-coefficient step (``ent_coef="auto"``).
    2. Both critic pairs (Alg. 2 lines 8-11): ``Q_r`` regresses on r_hat, ``Q_u`` on u_hat, each with its own target
       networks and optimizer. Their targets carry no entropy bonus: they estimate the two objectives of Eq. 2
       exactly, so the bounds used to normalize them below hold. With ``bounded_targets`` the bootstrapped
       next-state value is clipped to the discounted returns the replay buffer's signals allow
       (:meth:`target_value_bounds`).
    3. The objectives on the batch: ``J_k = mean_s min_i Q_k,i(s, a ~ pi(s))``, normalized by
       :class:`~sb3_hip3.mosaic.objectives.ObjectiveScale`: ``J_k_norm = (J_k - lo_k H) / ((hi_k - lo_k) H)``, where
       ``[lo_k, hi_k]`` is the per-step range of r_hat (k = r) or u_hat (k = u) and H the expected discounted
       episode length. J_k_norm = 0 is a policy that earns ``lo_k`` per step for H steps, 1 one that earns ``hi_k``.
       Any of ``reward_bounds``, ``utility_bounds`` and ``horizon`` not given is estimated from the replay buffer
       (5% / 95% quantiles, and ``H = 1 / (1 - gamma (1 - p))`` with p its termination rate per step), refreshed as
       the buffer grows; estimated bounds only widen, so a vector's target region does not move back.
    4. The actor step, on ``G_r = mean Q_r / (hi_r - lo_r)`` and ``G_u = mean Q_u / (hi_u - lo_u)`` (whose
       gradients are those of ``J_r_norm`` and ``J_u_norm`` up to the common factor H) and SAC's entropy bonus
       ``H = -alpha mean log pi``.

       - Correction stage (lines 12-16), while ``Psi < psi``: plain SAC on the objective that is behind
         (``J_r / J_u < v1 / v2`` -> ascend G_r + H, else G_u + H). One backward pass.
       - Ascent stage (lines 17-19): one backward pass each gives grad G_r and grad G_u (through actor and critics),
         grad Psi follows from them by the chain rule (``a grad G_r + b grad G_u`` with ``(a, b) = dPsi/dJ``),
         Frank-Wolfe (Eq. 5) gives beta, and the actor follows ``sum_k beta_k grad F_k + grad H``: the MGDA direction,
         which increases J_r, J_u and Psi to first order, plus the entropy regulariser with weight one. A third,
         actor-only backward pass gives grad H; folding H into the objectives instead would let MGDA's weights
         scale (even flip) the entropy bonus. With ``ascent_gram="actions"`` (MGDA-UB, Sener & Koltun 2018) the
         Gram matrix is that of the gradients with respect to the batch's reparameterised actions, the last
         quantity both objectives share: two critic-only backward passes, then one actor backward pass of
         ``sum_k w_k grad_a G_k`` and H together (the critics are not traversed again), about 3/5 of the exact
         stage's backward work. Its weights minimise an upper bound of the exact min-norm objective, so the step is
         a common ascent direction of (J_r, J_u, Psi) in action space, not always in parameter space.

         MGDA's direction is no longer than the shortest of the three gradients, and grad Psi vanishes as J aligns
         with v (``dPsi/dJ = (v / |v| - Psi J / |J|) / |J|`` for the cosine), so inside the cone the weight on
         ``(grad G_r, grad G_u)``, ``|w_r| + |w_u|``, falls far below the correction stage's 1 while the entropy
         bonus keeps weight one: measured 0.05-0.2 on the mini Hopper random pools
         (``benchmarks/results/switch/action-gradient.md``), so the actor there follows its entropy more than its
         critics. ``ascent_scale="unit"`` divides ``(w_r, w_u)`` by ``|w_r| + |w_u|``: MGDA's direction at the
         correction stage's strength. The default ``"mgda"`` is Alg. 2 as written.
    5. Polyak update of both target pairs.

    **About psi.** Table 6 gives ``psi = -0.999``. On the paper's cosine scale, and with both normalized objectives
    in the data's range [0, 1], ``cos(J, v) >= 0 > -0.999``: the correction stage would never run and every reference
    vector would train the same MGDA policy. That value makes sense on P3's similarity scale (``similarity="kl"``, 0 when
    aligned, ``psi = -1e-3`` in P3) only as "almost aligned", where ``-0.999 < -log 2`` still never binds. The default
    here is ``cos(10 deg) = 0.985``: a +-10 degree cone around v, narrower than the ~17-22 degree spacing of Eq. 3's
    five reference vectors with (tau_a, tau_b) = (0.1, 0.9), so each v owns its own region of the front. Pass
    ``constraint_threshold=-0.999`` to reproduce Table 6 literally.

    :param policy: ``"MlpPolicy"`` or a :class:`MOSAICPolicy` subclass.
    :param env: a VecEnv (or env) whose step infos carry ``info[uncertainty_key]`` (``ModelEnvVecEnv`` does).
    :param reference_vector: v = (v1, v2) in the normalized objective space, both components positive.
    :param constraint_threshold: psi, on the scale of ``similarity``; ``None``: cos(10 deg) for the cosine, -1e-3 for
        the KL scale.
    :param kappa: temperature of ``u_hat = exp(-u / kappa)`` (P3 uses 1.5; u is in the model's output units).
    :param uncertainty_key: info key of the uncertainty u.
    :param reward_bounds: ``(lo, hi)`` of r_hat per step that become J_r_norm's 0 and 1; ``None``: estimated from
        the replay buffer.
    :param utility_bounds: ``(lo, hi)`` of u_hat per step that become J_u_norm's 0 and 1; ``None``: estimated.
    :param horizon: H, the expected discounted episode length in steps; ``None``: estimated from the termination
        rate in the replay buffer.
    :param similarity: ``"cosine"`` (paper) or ``"kl"`` (P3), see :func:`alignment`.
    :param max_ent_coef: upper bound on the tuned alpha (Table 6: 1.0; alpha is in normalized-reward units here);
        ``None``: unbounded, as SB3's SAC.
    :param ent_coef_learning_rate: the temperature's own learning rate (see
        :func:`~sb3_hip3.common.temperature.fix_temperature_learning_rate`: in N updates Adam takes alpha at most
        ``exp(-N lr)`` below its start); ``None``: ``learning_rate``'s schedule, as SB3's SAC.
    :param ascent_gram: ``"parameters"`` (exact MGDA on the actor-parameter gradients, the paper's Eq. 5) or
        ``"actions"`` (MGDA-UB, cheaper; see step 4).
    :param ascent_scale: ``"mgda"`` (the ascent step's weights as MGDA gives them, Alg. 2) or ``"unit"`` (the same
        direction with ``|w_r| + |w_u| = 1``; see step 4). Logged: ``train/weight_r``, ``train/weight_u``.
    :param initial_q: ``(Q_r, Q_u)`` in critic units (reward x steps, steps) at which both critic pairs and their
        targets start: each Q network's output bias (its weights keep SB3's initialization, so the outputs start
        within about 1 of it). ``None`` (Alg. 2): SB3's initialization, outputs about 0. Not in the paper: a
        discounted value converges in about ``1 / (tau (1 - gamma))`` updates (5,000 at tau 0.02), and until then
        the normalized J that picks the stage and the lagging objective reads ``Q = 0`` at
        ``(-lo_r / (hi_r - lo_r), -lo_u / (hi_u - lo_u))``, wherever the data's signals lie; started at the data's
        mean returns (HiP3's ``critic_init="data"``) it reads the data's average policy. The Bellman fixed point is
        the same (``benchmarks/results/critic_start.md``).
    :param bounded_targets: clip each critic pair's bootstrapped value ``min_i Q_target,i(s', a')`` to
        :meth:`target_value_bounds`, the interval of discounted returns that any policy can earn on rewards (u_hat)
        in the range the replay buffer has held. Not in the paper: on model rollouts from a narrow dataset (Hopper
        random) the critics extrapolate past any attainable value and grow without bound
        (``benchmarks/results/critic_divergence-midi.md``); the clip leaves every attainable fixed point as it is.
        Logged: ``train/clipped_r``, ``train/clipped_u`` (the share of clipped values per batch).
    :param optimize_memory_usage: SAC's; only ``False`` (a clear error otherwise: the buffer needs every transition's
        own uncertainty).
    :param n_steps: SAC's n-step returns; only 1 (a clear error otherwise: Q_u's n-step target is not implemented).
    The remaining parameters are SAC's, with the same defaults.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    policy: MOSAICPolicy
    replay_buffer: MultiObjectiveReplayBuffer

    def __init__(
        self,
        policy: str | type[MOSAICPolicy],
        env: GymEnv | str,
        reference_vector: Sequence[float] = (0.5, 0.5),
        constraint_threshold: float | None = None,
        kappa: float = 1.5,
        uncertainty_key: str = "uncertainty",
        reward_bounds: tuple[float, float] | None = None,
        utility_bounds: tuple[float, float] | None = None,
        horizon: float | None = None,
        similarity: str = "cosine",
        max_ent_coef: float | None = None,
        ent_coef_learning_rate: float | None = None,
        ascent_gram: str = "parameters",
        ascent_scale: str = "mgda",
        initial_q: tuple[float, float] | None = None,
        bounded_targets: bool = False,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 100,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        reference = np.asarray(reference_vector, dtype=np.float64)
        if reference.shape != (2,) or not np.all(reference > 0):
            raise ValueError(f"reference_vector must be two positive numbers, got {reference_vector!r}")
        if similarity not in SIMILARITIES:
            raise ValueError(f"similarity must be one of {SIMILARITIES}, got {similarity!r}")
        if kappa <= 0:
            raise ValueError(f"kappa must be positive, got {kappa}")
        if optimize_memory_usage:
            raise ValueError(
                "MOSAIC does not support optimize_memory_usage=True: its replay buffer keeps each transition's "
                "uncertainty next to its own next observation, which the memory-saving layout does not store"
            )
        if n_steps != 1:
            raise ValueError(
                f"MOSAIC does not support n_steps={n_steps}: an n-step target of Q_u needs the discounted sum of "
                "u_hat = exp(-u / kappa) over the n steps, which SB3's n-step buffer does not compute; use n_steps=1"
            )
        if ascent_gram not in ASCENT_GRAMS:
            raise ValueError(f"ascent_gram must be one of {ASCENT_GRAMS}, got {ascent_gram!r}")
        if ascent_scale not in ASCENT_SCALES:
            raise ValueError(f"ascent_scale must be one of {ASCENT_SCALES}, got {ascent_scale!r}")
        _check_objective_settings(reward_bounds, utility_bounds, horizon, initial_q)
        if replay_buffer_class is None:
            replay_buffer_class = MultiObjectiveReplayBuffer
        if issubclass(replay_buffer_class, MultiObjectiveReplayBuffer):
            replay_buffer_kwargs = {"uncertainty_key": uncertainty_key, **(replay_buffer_kwargs or {})}
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=False,
            n_steps=1,
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            use_sde_at_warmup=use_sde_at_warmup,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.reference_vector = reference
        if constraint_threshold is None:
            constraint_threshold = DEFAULT_CONSTRAINT_THRESHOLDS[similarity]
        self.constraint_threshold = float(constraint_threshold)
        self.kappa = float(kappa)
        self.uncertainty_key = uncertainty_key
        self.reward_bounds = None if reward_bounds is None else (float(reward_bounds[0]), float(reward_bounds[1]))
        self.utility_bounds = None if utility_bounds is None else (float(utility_bounds[0]), float(utility_bounds[1]))
        self.horizon = None if horizon is None else float(horizon)
        self.similarity = similarity
        self.max_ent_coef = max_ent_coef
        self.ent_coef_learning_rate = checked_temperature_learning_rate(ent_coef_learning_rate)
        self.ascent_gram = ascent_gram
        self.ascent_scale = ascent_scale
        self.initial_q = None if initial_q is None else (float(initial_q[0]), float(initial_q[1]))
        self.bounded_targets = bool(bounded_targets)
        self.objective_scale: ObjectiveScale | None = None
        self._scale_refresh_rows = 0
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        super()._setup_model()
        if not isinstance(self.action_space, spaces.Box):
            raise ValueError(f"MOSAIC needs a Box action space, got {self.action_space}")
        self.batch_norm_stats_u = get_parameters_by_name(self.critic_u, ["running_"])
        self.batch_norm_stats_u_target = get_parameters_by_name(self.critic_u_target, ["running_"])
        if self.max_ent_coef is not None and self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
            cap_entropy_coefficient(self.ent_coef_optimizer, self.log_ent_coef, self.max_ent_coef)
        if self.ent_coef_learning_rate is not None and self.ent_coef_optimizer is not None:
            fix_temperature_learning_rate(self.ent_coef_optimizer, self.ent_coef_learning_rate)
        if self.initial_q is not None:
            self._start_critics_at(*self.initial_q)

    def _start_critics_at(self, q_r: float, q_u: float) -> None:
        """Set each Q network's output bias to its objective's start value; the targets copy their critics."""
        with th.no_grad():
            for critic, target, value in ((self.critic, self.critic_target, q_r), (self.critic_u, self.critic_u_target, q_u)):
                for q_network in critic.q_networks:
                    # SB3's critics end in a linear layer: its bias is where the output starts.
                    output_layer = cast(nn.Sequential, q_network)[-1]
                    assert isinstance(output_layer, nn.Linear)
                    output_layer.bias.fill_(value)
                target.load_state_dict(critic.state_dict())

    def _create_aliases(self) -> None:
        super()._create_aliases()
        self.critic_u = self.policy.critic_u
        self.critic_u_target = self.policy.critic_u_target

    # ------------------------------------------------------------------ the pieces of one gradient step

    def _buffer_scale(self) -> ObjectiveScale:
        """The objective scale of a sample of the replay buffer's transitions."""
        buffer = self.replay_buffer
        rows = buffer.buffer_size if buffer.full else buffer.pos
        cells = rows * buffer.n_envs
        picks = np.random.default_rng(self._n_updates).choice(cells, size=min(cells, SCALE_SAMPLE_SIZE), replace=False)
        row, env = np.divmod(picks, buffer.n_envs)
        terminals = buffer.dones[row, env] * (1.0 - buffer.timeouts[row, env])
        utilities = np.exp(-buffer.uncertainties[row, env] / self.kappa)
        return ObjectiveScale.from_transitions(buffer.rewards[row, env], utilities, terminals, self.gamma)

    def current_objective_scale(self) -> ObjectiveScale:
        """
        The scale :meth:`normalize_objectives` uses now: the given bounds and horizon, the rest estimated from the
        replay buffer (kept on the model, so a loaded model normalizes as the saved one did).
        """
        if self.reward_bounds is not None and self.utility_bounds is not None and self.horizon is not None:
            # All given (HiP3's case): built once, not at every gradient step.
            if self.objective_scale is None:
                self.objective_scale = ObjectiveScale(self.reward_bounds, self.utility_bounds, self.horizon)
            return self.objective_scale
        buffer = self.replay_buffer
        rows = 0 if buffer is None else (buffer.buffer_size if buffer.full else buffer.pos)
        if rows > 0 and (rows >= self._scale_refresh_rows or self.objective_scale is None):
            estimate = self._buffer_scale()
            self.objective_scale = estimate if self.objective_scale is None else self.objective_scale.widened(estimate)
            self._scale_refresh_rows = min(2 * rows, rows + SCALE_REFRESH_ROWS)
        estimated = self.objective_scale or ObjectiveScale((0.0, 1.0), (0.0, 1.0), 1.0 / (1.0 - self.gamma))
        return ObjectiveScale(
            self.reward_bounds or estimated.reward_bounds,
            self.utility_bounds or estimated.utility_bounds,
            self.horizon or estimated.horizon,
        )

    def reward_scale(self) -> float:
        """``hi_r - lo_r``: one step's reward range, the unit in which the actor sees ``Q_r`` (and alpha is measured)."""
        return self.current_objective_scale().reward_span

    def utility_weight(self) -> float:
        """
        The weight of ``Q_u`` against ``Q_r`` that the reference vector v puts on the critics, in reward units per
        unit of u_hat: ``(v_u / (hi_u - lo_u)) / (v_r / (hi_r - lo_r))``, so that ``Q_r + w Q_u`` is the critic of
        ``r + w u_hat`` and its gradient that of ``v_r J_r_norm + v_u J_u_norm`` up to a positive factor.
        """
        scale = self.current_objective_scale()
        v_r, v_u = (float(x) for x in self.reference_vector)
        return (v_u / scale.utility_span) / (v_r / scale.reward_span)

    def normalize_objectives(self, q_r: float | th.Tensor, q_u: float | th.Tensor) -> tuple[Any, Any]:
        """
        Map discounted returns ``(J_r, J_u)`` (critic units) into the normalized objective space (see step 3).

        :param q_r: estimate of J_r, the discounted return of r_hat.
        :param q_u: estimate of J_u, the discounted return of u_hat.
        :return: ``(J_r_norm, J_u_norm)`` of the same types: 0 and 1 are the per-step bounds held for H steps.
        """
        return self.current_objective_scale().normalize(q_r, q_u)

    def _entropy_coefficient_step(self, log_prob: th.Tensor) -> tuple[th.Tensor, float | None]:
        """SAC's temperature: the current alpha and, when it is learned, one step on its loss (Alg. 2 line 20)."""
        if self.ent_coef_optimizer is None or self.log_ent_coef is None:
            return self.ent_coef_tensor, None
        ent_coef = th.exp(self.log_ent_coef.detach())
        assert isinstance(self.target_entropy, float)
        ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
        self.ent_coef_optimizer.zero_grad()
        ent_coef_loss.backward()
        self.ent_coef_optimizer.step()
        return ent_coef, ent_coef_loss.item()

    def target_value_bounds(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """
        The discounted returns any policy can earn on the replay buffer's signals, per critic pair:
        ``Q_r`` in ``[min(0, r_min), max(0, r_max)] / (1 - gamma)`` (reward units x steps) and ``Q_u`` in
        ``[0, exp(-u_min / kappa)] / (1 - gamma)`` (steps), with ``r_min``, ``r_max`` and ``u_min`` the extremes of
        every transition the buffer has held; the 0s are an episode that terminates at once.

        :raises ValueError: if the replay buffer is empty.
        """
        reward_min, reward_max, uncertainty_min = self.replay_buffer.signal_ranges(self._vec_normalize_env)
        steps = 1.0 / (1.0 - self.gamma) if self.gamma < 1.0 else np.inf
        utility_max = float(np.exp(-uncertainty_min / self.kappa))
        return (min(0.0, reward_min) * steps, max(0.0, reward_max) * steps), (0.0, utility_max * steps)

    def _critic_loss(
        self,
        critic: Any,
        critic_target: Any,
        rewards: th.Tensor,
        data: MultiObjectiveReplayBufferSamples,
        next_actions: th.Tensor,
        value_bounds: tuple[float, float] | None = None,
    ) -> tuple[th.Tensor, float]:
        """
        The TD loss of a critic pair on its own reward (Alg. 2 lines 8-9), a differentiable scalar.

        :param value_bounds: ``(lo, hi)`` to clip the bootstrapped next-state value to; ``None``: no clip.
        :return: the loss and the share of the batch's next-state values the bounds clipped.
        """
        discounts = data.discounts if data.discounts is not None else self.gamma
        clipped = 0.0
        with th.no_grad():
            next_q, _ = th.min(th.cat(critic_target(data.next_observations, next_actions), dim=1), dim=1, keepdim=True)
            if value_bounds is not None:
                bounded = next_q.clamp(*value_bounds)
                clipped = float((bounded != next_q).float().mean())
                next_q = bounded
            target_q = rewards + (1 - data.dones) * discounts * next_q
        current_q = critic(data.observations, data.actions)
        loss = 0.5 * sum(F.mse_loss(q, target_q) for q in current_q)
        assert isinstance(loss, th.Tensor)
        return loss, clipped

    def _critics_step(
        self,
        data: MultiObjectiveReplayBufferSamples,
        next_actions: th.Tensor,
        logs: dict[str, list[float]],
        value_bounds: tuple[tuple[float, float], tuple[float, float]] | None = None,
    ) -> None:
        """
        One TD step of both critic pairs (Alg. 2 lines 8-11), ``Q_r`` on r_hat and ``Q_u`` on u_hat; their losses
        (and, given ``value_bounds``, the clipped shares) go into ``logs``.

        One backward pass for both losses: the pairs share no weight, so each receives exactly the gradient of its own
        loss (bit for bit what two passes give), for one pass of autograd's fixed cost instead of two.

        :param value_bounds: :meth:`target_value_bounds` to clip the pairs' bootstrapped values to; ``None``: no clip.
        """
        bounds_r, bounds_u = (None, None) if value_bounds is None else value_bounds
        utilities = th.exp(-data.uncertainties / self.kappa)
        loss_r, clipped_r = self._critic_loss(self.critic, self.critic_target, data.rewards, data, next_actions, bounds_r)
        loss_u, clipped_u = self._critic_loss(self.critic_u, self.critic_u_target, utilities, data, next_actions, bounds_u)
        self.critic.optimizer.zero_grad()
        self.critic_u.optimizer.zero_grad()
        (loss_r + loss_u).backward()
        self.critic.optimizer.step()
        self.critic_u.optimizer.step()
        logs["critic_loss"].append(loss_r.item())
        logs["critic_u_loss"].append(loss_u.item())
        if value_bounds is not None:
            logs["clipped_r"].append(clipped_r)
            logs["clipped_u"].append(clipped_u)

    def _policy_objectives(
        self, observations: th.Tensor, actions_pi: th.Tensor, log_prob: th.Tensor, ent_coef: th.Tensor
    ) -> tuple[list[th.Tensor], th.Tensor, th.Tensor]:
        """
        The actor's objectives on a batch: ``G_k = mean Q_k / (hi_k - lo_k)`` (the gradients of J_r_norm and J_u_norm
        up to the common factor H), SAC's entropy bonus ``H = -alpha mean log pi``, and
        the normalized objective vector.

        :param observations: batch of states (batch, obs_dim).
        :param actions_pi: reparameterised actions of the current policy on them.
        :param log_prob: their log-probabilities, shape (batch, 1).
        :param ent_coef: alpha.
        :return: ``[G_r, G_u]`` and ``H`` (scalars, differentiable in the actor) and ``J_norm`` (2,), detached.
        """
        q_r = th.min(th.cat(self.critic(observations, actions_pi), dim=1), dim=1, keepdim=True)[0]
        q_u = th.min(th.cat(self.critic_u(observations, actions_pi), dim=1), dim=1, keepdim=True)[0]
        scale = self.current_objective_scale()
        objectives = [(q_r / scale.reward_span).mean(), (q_u / scale.utility_span).mean()]
        entropy_bonus = -(ent_coef * log_prob).mean()
        j_norm = th.stack(scale.normalize(q_r.mean(), q_u.mean())).detach()
        return objectives, entropy_bonus, j_norm

    def _alignment_and_gradient(self, j_norm: th.Tensor, reference: th.Tensor) -> tuple[float, np.ndarray]:
        """Psi(J, v) and dPsi/dJ (2,), the chain-rule factors that turn grad J into grad Psi."""
        j_norm = j_norm.detach().requires_grad_(True)
        psi = alignment(j_norm, reference, self.similarity)
        psi_gradient = th.autograd.grad(psi, j_norm)[0]
        return psi.item(), psi_gradient.cpu().numpy().astype(np.float64)

    @staticmethod
    def _actor_gradients(objectives: Sequence[th.Tensor], parameters: Sequence[th.Tensor]) -> list[list[th.Tensor]]:
        """
        Actor-parameter gradients of each scalar objective, one backward pass each.

        ``autograd.grad`` on the actor's parameters only: unlike ``loss.backward()`` (what SAC does), no critic
        weight gradient is computed, which would be thrown away.

        :param objectives: scalar objectives, differentiable in the actor.
        :param parameters: the actor's trainable parameters.
        :return: per objective, one gradient tensor per parameter (zeros where it does not depend on one).
        """
        gradients = []
        for i, objective in enumerate(objectives):
            grads = th.autograd.grad(objective, parameters, retain_graph=i + 1 < len(objectives), allow_unused=True)
            gradients.append([th.zeros_like(p) if g is None else g for p, g in zip(parameters, grads)])
        return gradients

    def _ascent_direction(
        self,
        objectives: Sequence[th.Tensor],
        entropy_bonus: th.Tensor,
        actions_pi: th.Tensor,
        psi_gradient: np.ndarray,
        parameters: Sequence[th.Tensor],
    ) -> tuple[np.ndarray, np.ndarray, list[list[th.Tensor]], list[float]]:
        """
        The ascent stage's step (Alg. 2 lines 17-19): MGDA's weights and the actor-parameter gradient of
        ``w_r G_r + w_u G_u + H``, as gradients and the weights :meth:`_actor_step` combines them with.

        :param objectives: ``[G_r, G_u]`` on the batch, differentiable in the actor through ``actions_pi``.
        :param entropy_bonus: H.
        :param actions_pi: the batch's reparameterised actions (batch, action_dim).
        :param psi_gradient: dPsi/dJ (2,).
        :param parameters: the actor's trainable parameters.
        :return: ``beta`` (3,), the weights ``(w_r, w_u)``, and the step's gradient terms (each one tensor per actor
            parameter) with their weights.
        """
        if self.ascent_gram == "actions":
            action_gradients = [th.autograd.grad(g, actions_pi, retain_graph=True)[0] for g in objectives]
            flat = th.stack([g.reshape(-1) for g in action_gradients]).double()
            beta, weights = ascent_weights((flat @ flat.T).cpu().numpy(), psi_gradient)
            weights = self._scale_ascent(weights)
            combined = float(weights[0]) * action_gradients[0] + float(weights[1]) * action_gradients[1]
            # One pass through the actor for both terms: the weighted objectives enter through the actions only.
            grads = th.autograd.grad([actions_pi, entropy_bonus], parameters, grad_outputs=[combined, None], allow_unused=True)
            return beta, weights, [[th.zeros_like(p) if g is None else g for p, g in zip(parameters, grads)]], [1.0]
        gradients = self._actor_gradients([*objectives, entropy_bonus], parameters)
        flat = th.stack([th.cat([g.reshape(-1) for g in grads]) for grads in gradients[:2]]).double()
        beta, weights = ascent_weights((flat @ flat.T).cpu().numpy(), psi_gradient)
        weights = self._scale_ascent(weights)
        return beta, weights, gradients, [weights[0], weights[1], 1.0]

    def _scale_ascent(self, weights: np.ndarray) -> np.ndarray:
        """MGDA's weights on ``(grad G_r, grad G_u)`` as they are, or (``ascent_scale="unit"``) with unit L1 norm."""
        total = float(np.abs(weights).sum())
        if self.ascent_scale == "mgda" or total == 0.0:
            return weights
        return weights / total

    def _actor_step(self, gradients: list[list[th.Tensor]], weights: Sequence[float], parameters: Sequence[th.Tensor]) -> None:
        """Ascend ``sum_k weights_k gradients_k`` (one tensor per parameter in ``parameters``) with the actor's optimizer."""
        self.actor.optimizer.zero_grad()
        for i, parameter in enumerate(parameters):
            parameter.grad = -th.stack([float(w) * grads[i] for w, grads in zip(weights, gradients)]).sum(dim=0)
        self.actor.optimizer.step()

    # ------------------------------------------------------------------ Algorithm 2

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer, self.critic_u.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        self._update_learning_rate(optimizers)
        reference = th.as_tensor(self.reference_vector, dtype=th.float32, device=self.device)
        logs: dict[str, list[float]] = {
            key: [] for key in ("stage", "psi", "beta_r", "beta_u", "beta_psi", "weight_r", "weight_u", "J_r", "J_u")
        }
        logs.update(critic_loss=[], critic_u_loss=[], clipped_r=[], clipped_u=[], actor_loss=[], ent_coef=[], ent_coef_loss=[])
        actor_objective: th.Tensor
        # Listed once per call, not walked through the modules at every step.
        actor_parameters = [p for p in self.actor.parameters() if p.requires_grad]
        critic_parameters = [*self.critic.parameters(), *self.critic_u.parameters()]
        critic_target_parameters = [*self.critic_target.parameters(), *self.critic_u_target.parameters()]
        # The buffer does not change during one call: its bounds hold for every step of it.
        value_bounds = self.target_value_bounds() if self.bounded_targets else None

        for gradient_step in range(gradient_steps):
            data: MultiObjectiveReplayBufferSamples = self.replay_buffer.sample(  # type: ignore[assignment]
                batch_size, env=self._vec_normalize_env
            )
            if self.use_sde:
                self.actor.reset_noise()
            actions_pi, log_prob = self.actor.action_log_prob(data.observations)
            log_prob = log_prob.reshape(-1, 1)

            # Temperature (line 20; first, as in SAC: this step's losses use alpha from before its update).
            ent_coef, ent_coef_loss = self._entropy_coefficient_step(log_prob)
            logs["ent_coef"].append(ent_coef.item())
            if ent_coef_loss is not None:
                logs["ent_coef_loss"].append(ent_coef_loss)

            # Critics of r_hat and u_hat (lines 8-11).
            with th.no_grad():
                next_actions, _ = self.actor.action_log_prob(data.next_observations)
            self._critics_step(data, next_actions, logs, value_bounds)

            # Objectives J = (J_r, J_u) on the batch, normalized, and the constraint Psi(J, v) with dPsi/dJ.
            (g_r, g_u), entropy_bonus, j_norm = self._policy_objectives(data.observations, actions_pi, log_prob, ent_coef)
            psi, psi_gradient = self._alignment_and_gradient(j_norm, reference)
            objectives = j_norm.cpu().numpy().astype(np.float64)

            if psi < self.constraint_threshold:
                # Correction stage (lines 12-16): plain SAC on the objective that lags behind v.
                stage, weights = CORRECTION, correction_weights(objectives, self.reference_vector)
                beta = np.append(weights, 0.0)
                actor_objective = (g_r if weights[0] == 1.0 else g_u) + entropy_bonus
                self._actor_step(self._actor_gradients([actor_objective], actor_parameters), [1.0], actor_parameters)
            else:
                # Ascent stage (lines 17-19): MGDA over (J_r, J_u, Psi) with grad Psi by the chain rule, plus SAC's
                # entropy bonus with weight one (it regularises the step; it is not one of the objectives).
                stage = ASCENT
                beta, weights, terms, term_weights = self._ascent_direction(
                    [g_r, g_u], entropy_bonus, actions_pi, psi_gradient, actor_parameters
                )
                self._actor_step(terms, term_weights, actor_parameters)
                actor_objective = float(weights[0]) * g_r + float(weights[1]) * g_u + entropy_bonus
            actor_loss = -actor_objective

            for key, value in zip(
                ("stage", "psi", "beta_r", "beta_u", "beta_psi", "weight_r", "weight_u"), (stage, psi, *beta, *weights)
            ):
                logs[key].append(float(value))
            logs["J_r"].append(float(objectives[0]))
            logs["J_u"].append(float(objectives[1]))
            logs["actor_loss"].append(float(actor_loss.item()))

            if gradient_step % self.target_update_interval == 0:
                polyak_update(critic_parameters, critic_target_parameters, self.tau)
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)
                polyak_update(self.batch_norm_stats_u, self.batch_norm_stats_u_target, 1.0)

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for key, values in logs.items():
            if values:
                self.logger.record(f"train/{key}", float(np.mean(values)))

    def learn(
        self: SelfMOSAIC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "MOSAIC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMOSAIC:
        """SAC's ``learn``, its TensorBoard runs named ``MOSAIC_<n>`` (as sb3-contrib's TQC names its own)."""
        return super().learn(
            total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    # ------------------------------------------------------------------ evaluation and persistence

    @th.no_grad()
    def estimate_objectives(self, observations: np.ndarray) -> np.ndarray:
        """
        The critics' normalized ``(J_r, J_u)`` of the current (deterministic) policy on the given states.

        :param observations: states, shape (n, obs_dim).
        :return: array (2,) in the normalized objective space.
        """
        self.policy.set_training_mode(False)
        obs_tensor, _ = self.policy.obs_to_tensor(observations)
        actions = self.actor(obs_tensor, deterministic=True)
        q_r = th.min(th.cat(self.critic(obs_tensor, actions), dim=1), dim=1)[0].mean().item()
        q_u = th.min(th.cat(self.critic_u(obs_tensor, actions), dim=1), dim=1)[0].mean().item()
        return np.array(self.normalize_objectives(q_r, q_u))

    def to_sac(self) -> SAC:
        """
        The policy as a plain SB3 :class:`~stable_baselines3.SAC`: the same actor, ``Q_r`` critic pair (and targets)
        and temperature, without the ``Q_u`` pair. Its ``save`` writes a zip that ``SAC.load`` reads, and it acts
        exactly as this model does (the temperature is converted from MOSAIC's reward-range units to reward units).
        """
        scale = self.reward_scale()
        fixed_alpha = None if self.log_ent_coef is not None else float(self.ent_coef_tensor.item()) * scale
        sac = SAC(
            "MlpPolicy",
            _SpacesOnlyEnv(self.observation_space, self.action_space),
            ent_coef="auto" if fixed_alpha is None else fixed_alpha,
            learning_rate=self.learning_rate,
            batch_size=self.batch_size,
            tau=self.tau,
            gamma=self.gamma,
            policy_kwargs=self.policy_kwargs,
            device=self.device,
        )
        sac.actor.load_state_dict(self.actor.state_dict())
        sac.critic.load_state_dict(self.critic.state_dict())
        sac.critic_target.load_state_dict(self.critic_target.state_dict())
        if self.log_ent_coef is not None and sac.log_ent_coef is not None:
            with th.no_grad():
                sac.log_ent_coef.copy_(self.log_ent_coef + np.log(scale))
        sac.env = None
        return sac

    @classmethod
    def load(  # type: ignore[override]
        cls,
        path: Any,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> "MOSAIC":
        """
        SB3's ``load``; an ``env`` whose observations differ from the saved space only in dtype (a real MuJoCo env's
        float64 for a policy trained in the float32 model env) is given the saved dtype, so a pool policy deploys on
        the real task as it is.
        """
        if env is not None:
            data, _, _ = load_from_zip_file(path, device=device, custom_objects=custom_objects, load_data=True)
            if hasattr(path, "seek"):
                path.seek(0)
            if data is None or "observation_space" not in data:
                raise ValueError(f"{path} is not an SB3 model zip with an observation space")
            saved = data["observation_space"]
            env = cls._wrap_env(env, data.get("verbose", 0))
            if env.observation_space != saved and same_box_but_dtype(env.observation_space, saved):
                env = VecCastObservation(env, saved)
        return super().load(
            path, env=env, device=device, custom_objects=custom_objects, print_system_info=print_system_info,
            force_reset=force_reset, **kwargs,
        )  # fmt: skip

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "critic_u", "critic_u_target"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "critic_u.optimizer"], variables
