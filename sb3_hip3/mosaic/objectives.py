"""
Where MOSAIC's normalized objective space puts 0 and 1: the scale on which reference vectors are read.

A reference vector v says "J_r : J_u = v1 : v2", so it steers only if both normalized objectives start from a common,
meaningful zero. Dividing J by a fixed bound (the old ``(J_r - min(0, r_min) H) / (range H)``) puts that zero in the
middle of the reward range whenever rewards can be negative (J_r = 0 maps to 0.5 for rewards in [-1, 1], 0.37 on
Hopper random), and it assumes episodes never end (H = 1 / (1 - gamma)), which squeezes a one-step task's J into
[0.495, 0.505]. Either way J points along the r axis whatever the policy does, and every vector climbs G_u.

Here each objective is normalized by the range of its own per-step signal (r_hat, u_hat) held for the expected
discounted episode length H:

    J_k_norm = (J_k - lo_k H) / ((hi_k - lo_k) H),    H = 1 / (1 - gamma (1 - p))

with ``[lo_k, hi_k]`` the 5% and 95% quantiles of the signal per step and p the per-step termination rate, on the
data the learner sees (or, in HiP3, on the offline dataset). J_k_norm = 0 is a policy that collects ``lo_k`` per
step for H steps (on the data: its low end), J_k_norm = 1 one that collects ``hi_k`` (its high end); values
outside [0, 1] mean beyond the data's range. The map is affine in J, so it changes neither the policy gradient's
direction per objective nor the optimum of either objective, and it is invariant to any affine change of the
rewards (a, a - 1 and a + 1 give the same normalized objectives).
"""

from dataclasses import dataclass

import numpy as np

#: Quantiles of the per-step signals that become the objective space's 0 and 1.
SCALE_QUANTILES = (0.05, 0.95)


def _span(bounds: tuple[float, float]) -> float:
    span = bounds[1] - bounds[0]
    # A constant signal (e.g. an env that always pays 1) has no range: leave that objective unscaled.
    return span if span > 1e-8 else 1.0


@dataclass(frozen=True)
class ObjectiveScale:
    """
    The affine map from discounted returns ``(J_r, J_u)`` to MOSAIC's normalized objective space.

    :param reward_bounds: ``(lo, hi)`` of r_hat per step (reward units).
    :param utility_bounds: ``(lo, hi)`` of u_hat = exp(-u / kappa) per step, in (0, 1].
    :param horizon: H, the expected discounted episode length (steps), 1 for one-step episodes and
        ``1 / (1 - gamma)`` for episodes that never terminate.
    """

    reward_bounds: tuple[float, float]
    utility_bounds: tuple[float, float]
    horizon: float

    def __post_init__(self) -> None:
        for name in ("reward_bounds", "utility_bounds"):
            # Plain float pairs whatever came in (SB3's zips store tuples as JSON lists).
            low, high = (float(x) for x in getattr(self, name))
            object.__setattr__(self, name, (low, high))
            if not (np.isfinite(low) and np.isfinite(high) and low <= high):
                raise ValueError(f"{name} must be finite (lo, hi) with lo <= hi, got {getattr(self, name)!r}")
        object.__setattr__(self, "horizon", float(self.horizon))
        if not (np.isfinite(self.horizon) and self.horizon >= 1.0):
            raise ValueError(f"horizon must be a number of steps >= 1, got {self.horizon!r}")

    @property
    def reward_span(self) -> float:
        """``hi - lo`` of r_hat per step: the unit in which the actor sees ``Q_r``."""
        return _span(self.reward_bounds)

    @property
    def utility_span(self) -> float:
        """``hi - lo`` of u_hat per step: the unit in which the actor sees ``Q_u``."""
        return _span(self.utility_bounds)

    def normalize(self, j_r, j_u):  # type: ignore[no-untyped-def]
        """
        ``(J_r_norm, J_u_norm)`` of discounted returns (floats, arrays or tensors, any matching shapes).

        :param j_r: J_r, the discounted return of r_hat (reward units x steps).
        :param j_u: J_u, the discounted return of u_hat (steps).
        """
        r_norm = (j_r - self.reward_bounds[0] * self.horizon) / (self.reward_span * self.horizon)
        u_norm = (j_u - self.utility_bounds[0] * self.horizon) / (self.utility_span * self.horizon)
        return r_norm, u_norm

    def normalize_per_step(self, r_per_step, u_per_step):  # type: ignore[no-untyped-def]
        """The same map for per-step means (a return divided by its length): ``(x - lo) / (hi - lo)``."""
        return (
            (r_per_step - self.reward_bounds[0]) / self.reward_span,
            (u_per_step - self.utility_bounds[0]) / self.utility_span,
        )

    def widened(self, other: "ObjectiveScale") -> "ObjectiveScale":
        """The union of both scales' bounds, with ``other``'s horizon (the newer estimate)."""
        return ObjectiveScale(
            (min(self.reward_bounds[0], other.reward_bounds[0]), max(self.reward_bounds[1], other.reward_bounds[1])),
            (min(self.utility_bounds[0], other.utility_bounds[0]), max(self.utility_bounds[1], other.utility_bounds[1])),
            other.horizon,
        )

    @classmethod
    def from_transitions(
        cls, rewards: np.ndarray, utilities: np.ndarray, terminals: np.ndarray, gamma: float
    ) -> "ObjectiveScale":
        """
        Estimate the scale from transitions.

        :param rewards: r_hat per transition, shape (n,).
        :param utilities: u_hat per transition, shape (n,).
        :param terminals: true terminations (not time limits), shape (n,), bool or 0/1.
        :param gamma: the discount factor.
        """
        rewards, utilities = np.asarray(rewards, np.float64).ravel(), np.asarray(utilities, np.float64).ravel()
        if rewards.size == 0 or rewards.size != utilities.size:
            raise ValueError(f"Need matching non-empty rewards and utilities, got {rewards.size} and {utilities.size}")
        if not (np.isfinite(rewards).all() and np.isfinite(utilities).all()):
            raise ValueError("Rewards or utilities contain non-finite values")
        termination_rate = float(np.mean(np.asarray(terminals, np.float64)))
        horizon = 1.0 / (1.0 - gamma * (1.0 - termination_rate)) if gamma * (1.0 - termination_rate) < 1.0 else np.inf
        if not np.isfinite(horizon):
            raise ValueError("gamma = 1 on episodes that never terminate: the discounted episode length is infinite")
        bounds = [tuple(float(x) for x in np.quantile(values, SCALE_QUANTILES)) for values in (rewards, utilities)]
        return cls(bounds[0], bounds[1], horizon)  # type: ignore[arg-type]
