"""The objective scale and kappa that every MOSAIC learner of a pool shares, read from the dataset and the model."""

import numpy as np

from sb3_hip3.common.uncertainty import auto_kappa
from sb3_hip3.data import OfflineDataset
from sb3_hip3.dynamics.ensemble import ProbabilisticEnsemble
from sb3_hip3.mosaic.objectives import ObjectiveScale

#: Dataset transitions on which the fitted model's u sets kappa="auto" and the objective scale.
SCALE_SAMPLE_SIZE = 20_000


def dataset_objective_scale(
    ensemble: ProbabilisticEnsemble,
    dataset: OfflineDataset,
    gamma: float,
    kappa: float | str = "auto",
    seed: int | None = None,
) -> tuple[float, ObjectiveScale]:
    """
    kappa and MOSAIC's objective scale on the dataset: the fitted model's u on a sample of its transitions gives
    kappa (``"auto"``: median u_hat 0.5, :func:`~sb3_hip3.common.uncertainty.auto_kappa`) and u_hat; the scale is the
    sample's 5% / 95% per-step quantiles of r and u_hat and its termination rate.

    Shared by all reference vectors, so that they are read in one objective space; the reward quantiles come from
    the data, not from each learner's own model rollouts, so no learner's target region follows its own policy.

    :param ensemble: the model fitted on ``dataset``.
    :param dataset: the offline data.
    :param gamma: the discount factor.
    :param kappa: ``"auto"`` or a positive temperature (units of u).
    :param seed: seed of the sample.
    :return: ``(kappa, scale)``.
    """
    kappa_value, rewards, utilities, terminals = _dataset_signals(ensemble, dataset, kappa, seed)
    return kappa_value, ObjectiveScale.from_transitions(rewards, utilities, terminals, gamma)


def dataset_mean_returns(
    ensemble: ProbabilisticEnsemble, dataset: OfflineDataset, scale: ObjectiveScale, kappa: float, seed: int | None = None
) -> tuple[float, float]:
    """
    ``(J_r, J_u)`` of the data's average policy: the mean r and u_hat per step over the sample of
    :func:`dataset_objective_scale` (the same ``seed``), each held for the scale's horizon H.

    :param kappa: the temperature the scale was made with (units of u).
    :return: ``(H mean r, H mean u_hat)``, in reward x steps and steps: MOSAIC's ``initial_q`` under HiP3's
        ``critic_init="data"``.
    """
    _, rewards, utilities, _ = _dataset_signals(ensemble, dataset, kappa, seed)
    return float(scale.horizon * rewards.mean()), float(scale.horizon * utilities.mean())


def _dataset_signals(
    ensemble: ProbabilisticEnsemble, dataset: OfflineDataset, kappa: float | str, seed: int | None
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """kappa, and r, u_hat and the terminations on a seeded sample of the dataset's transitions, each shape (n,)."""
    rng = np.random.default_rng(seed)
    n = len(dataset.rewards)
    rows = np.sort(rng.choice(n, size=min(n, SCALE_SAMPLE_SIZE), replace=False))
    uncertainty = ensemble.predict(dataset.observations[rows], dataset.actions[rows], deterministic=True)[2]
    kappa_value = auto_kappa(uncertainty) if kappa == "auto" else float(kappa)
    return kappa_value, dataset.rewards[rows], np.exp(-uncertainty / kappa_value), dataset.terminals[rows]
