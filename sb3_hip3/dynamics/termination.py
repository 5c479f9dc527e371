"""
Termination functions of the MuJoCo locomotion envs, computed from observations (for learned-model rollouts).

Every function has the signature ``fn(obs, actions, next_obs) -> terminated``, with ``obs`` and ``next_obs`` of shape
``(n, obs_dim)``, ``actions`` of shape ``(n, act_dim)`` and a boolean ``terminated`` of shape ``(n,)``. Only ``next_obs``
decides, as in gymnasium, where ``terminated`` is the health check of the state reached by the step; ``obs`` and
``actions`` are part of the signature so every family shares one interface.

They reproduce gymnasium v4's health checks (``is_healthy`` of ``Hopper-v4`` / ``Walker2d-v4`` with their default ranges)
on the observation layout of ``exclude_current_positions_from_observation=True``, where ``next_obs[:, 0]`` is the torso
height ``z`` (m) and ``next_obs[:, 1]`` the torso angle (rad). They hold for the novel-task envs too, which keep the v4
health ranges. Two deliberate differences:

- **Non-finite rows terminate in every family**, HalfCheetah included (which otherwise never terminates): a learned model
  whose prediction has diverged to NaN/inf must stop that rollout, or the non-finite state would be fed back into the
  model and the policy and poison the synthetic data. The simulator itself never returns such observations.
- **Hopper's unclipped velocity check cannot be reproduced.** Hopper's health check bounds ``state_vector()[2:]``
  (angle, joint angles and the *unclipped* ``qvel``) to (-100, 100), but its observation clips ``qvel`` to [-10, 10]. The
  velocity part of that check can therefore never fail on observations: a true state with ``|qvel| >= 100`` terminates
  in the env but not here. Such velocities do not occur in ordinary rollouts. (Walker2d has no state-range check.)

float32 observations (the datasets are float32) are compared in float32, against the thresholds rounded to float32.
Rounding to nearest is monotonic, so a float32 value strictly above (below) the rounded threshold comes from a float64
value strictly above (below) the true threshold, and the result is then exactly the env's. The only undecidable value
is the one equal to the rounded threshold (its float64 origin may lie on either side): being on the boundary, it fails
the strict inequality and counts as terminated, the conservative side for a model rollout. Upcasting to float64 instead
would settle that value by the direction the threshold happened to round (0.7 rounds down, 0.8 up), inconsistently
between thresholds. In general every floating dtype is compared in its own precision; other dtypes are cast to float64.
"""

from collections.abc import Callable

import numpy as np

from sb3_hip3.common.families import env_family

#: ``fn(obs (n, obs_dim), actions (n, act_dim), next_obs (n, obs_dim)) -> terminated (n,) bool``.
TerminationFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]

# Observation sizes with exclude_current_positions_from_observation=True.
_OBS_DIMS = {"hopper": 11, "walker2d": 17, "halfcheetah": 17}

# gymnasium v4 defaults: healthy_state_range, healthy_z_range (m), healthy_angle_range (rad).
_HOPPER_STATE_RANGE = (-100.0, 100.0)
_HOPPER_Z_RANGE = (0.7, float("inf"))
_HOPPER_ANGLE_RANGE = (-0.2, 0.2)
_WALKER2D_Z_RANGE = (0.8, 2.0)
_WALKER2D_ANGLE_RANGE = (-1.0, 1.0)


def _validated_next_obs(next_obs: np.ndarray, family: str) -> np.ndarray:
    """Return ``next_obs`` as a floating array of shape ``(n, obs_dim)`` of ``family``, or raise ``ValueError``."""
    next_obs = np.asarray(next_obs)
    obs_dim = _OBS_DIMS[family]
    if next_obs.ndim != 2 or next_obs.shape[1] != obs_dim:
        raise ValueError(
            f"{family} termination expects next_obs of shape (n, {obs_dim}) "
            f"(exclude_current_positions_from_observation=True), got {next_obs.shape}"
        )
    if not np.issubdtype(next_obs.dtype, np.floating):
        next_obs = next_obs.astype(np.float64)
    return next_obs


def _strictly_inside(values: np.ndarray, bounds: tuple[float, float]) -> np.ndarray:
    """Elementwise ``low < values < high``, compared in the precision of ``values`` (see the module docstring)."""
    low, high = np.asarray(bounds, dtype=values.dtype)
    return (low < values) & (values < high)


def _non_finite_rows(next_obs: np.ndarray) -> np.ndarray:
    return ~np.isfinite(next_obs).all(axis=1)


def hopper_termination(obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """
    ``Hopper-v4``'s ``terminated``: the state reached is unhealthy, or ``next_obs`` is not finite.

    Healthy means ``z`` in (0.7, inf) m, angle in (-0.2, 0.2) rad and ``next_obs[:, 1:]`` (angle, joint angles,
    velocities clipped to [-10, 10]) in (-100, 100), all strict; the clipped velocities make the env's unclipped
    velocity bound unobservable (see the module docstring).

    :param obs: observations before the step, shape ``(n, 11)``; unused.
    :param actions: actions, shape ``(n, 3)``; unused.
    :param next_obs: observations after the step, shape ``(n, 11)``.
    :return: ``terminated``, boolean, shape ``(n,)``.
    """
    next_obs = _validated_next_obs(next_obs, "hopper")
    healthy = (
        _strictly_inside(next_obs[:, 1:], _HOPPER_STATE_RANGE).all(axis=1)
        & _strictly_inside(next_obs[:, 0], _HOPPER_Z_RANGE)
        & _strictly_inside(next_obs[:, 1], _HOPPER_ANGLE_RANGE)
    )
    return ~healthy | _non_finite_rows(next_obs)


def walker2d_termination(obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """
    ``Walker2d-v4``'s ``terminated``: the state reached is unhealthy, or ``next_obs`` is not finite.

    Healthy means ``z`` in (0.8, 2.0) m and angle in (-1, 1) rad, both strict.

    :param obs: observations before the step, shape ``(n, 17)``; unused.
    :param actions: actions, shape ``(n, 6)``; unused.
    :param next_obs: observations after the step, shape ``(n, 17)``.
    :return: ``terminated``, boolean, shape ``(n,)``.
    """
    next_obs = _validated_next_obs(next_obs, "walker2d")
    healthy = _strictly_inside(next_obs[:, 0], _WALKER2D_Z_RANGE) & _strictly_inside(next_obs[:, 1], _WALKER2D_ANGLE_RANGE)
    return ~healthy | _non_finite_rows(next_obs)


def halfcheetah_termination(obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """
    ``HalfCheetah-v4`` never terminates; only a non-finite ``next_obs`` (a diverged model) ends a rollout.

    :param obs: observations before the step, shape ``(n, 17)``; unused.
    :param actions: actions, shape ``(n, 6)``; unused.
    :param next_obs: observations after the step, shape ``(n, 17)``.
    :return: ``terminated``, boolean, shape ``(n,)``.
    """
    return _non_finite_rows(_validated_next_obs(next_obs, "halfcheetah"))


_TERMINATION_FNS: dict[str, TerminationFn] = {
    "hopper": hopper_termination,
    "walker2d": walker2d_termination,
    "halfcheetah": halfcheetah_termination,
}


def get_termination_fn(env_id_or_family: str) -> TerminationFn:
    """
    Return the termination function of an env family.

    :param env_id_or_family: a gymnasium id (``"Hopper-v4"``, ``"HopperNovel-v4"``), a dataset name
        (``"hopper-medium-replay-v2"``) or a family name (``"hopper"``).
    :return: one of :func:`hopper_termination`, :func:`walker2d_termination`, :func:`halfcheetah_termination`.
    :raises ValueError: naming ``env_id_or_family`` if it belongs to no known family.
    """
    return _TERMINATION_FNS[env_family(env_id_or_family)]
