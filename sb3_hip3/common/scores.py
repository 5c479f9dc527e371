"""D4RL normalized scores: ``100 * (return - random) / (expert - random)`` with D4RL's reference returns."""

import numpy as np

from sb3_hip3.common.families import env_family

#: D4RL's reference returns per env family: (random policy return, expert policy return), undiscounted, 1000 steps.
REFERENCE_RETURNS: dict[str, tuple[float, float]] = {
    "hopper": (-20.272305, 3234.3),
    "halfcheetah": (-280.178953, 12135.0),
    "walker2d": (1.629008, 4592.3),
}


def reference_returns(env_family_or_id: str) -> tuple[float, float]:
    """
    Return D4RL's (random, expert) reference returns for an env family, gymnasium id or dataset name.

    :raises ValueError: for an env family D4RL has no reference returns for.
    """
    return REFERENCE_RETURNS[env_family(env_family_or_id)]


def normalized_score(env_family_or_id: str, returns: float | np.ndarray | list) -> float | np.ndarray:
    """
    D4RL normalized score of undiscounted episode returns.

    :param env_family_or_id: ``"hopper"``, ``"Hopper-v4"``, ``"HopperNovel-v4"``, ``"hopper-medium-v2"`` ...
    :param returns: one return or an array of returns (any shape), in the env's reward units.
    :return: ``100 * (returns - random) / (expert - random)``; a float for a scalar input, else an array of the same shape.
    """
    random_return, expert_return = reference_returns(env_family_or_id)
    scores = 100.0 * (np.asarray(returns, dtype=np.float64) - random_return) / (expert_return - random_return)
    return float(scores) if scores.ndim == 0 else scores


def raw_return(env_family_or_id: str, score: float | np.ndarray) -> float | np.ndarray:
    """Inverse of :func:`normalized_score`: the undiscounted return that has the given normalized score."""
    random_return, expert_return = reference_returns(env_family_or_id)
    returns = random_return + np.asarray(score, dtype=np.float64) / 100.0 * (expert_return - random_return)
    return float(returns) if returns.ndim == 0 else returns
