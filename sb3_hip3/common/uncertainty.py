"""The pessimism objective's scale: the temperature kappa of ``u_hat = exp(-u / kappa)``."""

import numpy as np

#: u_hat that ``kappa="auto"`` gives the median transition of the data.
AUTO_KAPPA_MEDIAN_UTILITY = 0.5


def auto_kappa(uncertainties: np.ndarray, median_utility: float = AUTO_KAPPA_MEDIAN_UTILITY) -> float:
    """
    The kappa under which the median of ``u_hat = exp(-u / kappa)`` over ``uncertainties`` is ``median_utility``.

    u is in the model's output units (a norm over all next-state dimensions and the reward), which differ by an
    order of magnitude between envs (HalfCheetah's median on its data is ~20x Hopper's), so one fixed kappa leaves
    u_hat near 0 (flat in the action) on one env and near 1 on another. Scaling kappa by the data's own median u
    puts the data at the middle of (0, 1), where u_hat is steepest in u, and leaves room to fall off the data.

    :param uncertainties: u on transitions of the dataset, shape (n,), non-negative.
    :param median_utility: target median u_hat, in (0, 1).
    :return: kappa > 0, in the units of u.
    :raises ValueError: if ``uncertainties`` is empty, not finite, or all zero.
    """
    u = np.asarray(uncertainties, dtype=np.float64).reshape(-1)
    if u.size == 0 or not np.isfinite(u).all():
        raise ValueError(f"auto_kappa needs finite uncertainties, got {u.size} values with non-finite ones")
    if not 0.0 < median_utility < 1.0:
        raise ValueError(f"median_utility must be in (0, 1), got {median_utility}")
    median = float(np.median(u))
    if median <= 0.0:
        raise ValueError("auto_kappa: the median uncertainty on the data is 0, so no kappa gives u_hat a scale")
    return median / float(np.log(1.0 / median_utility))
