"""
Pareto dominance, non-dominated sorting and front indicators, plus HiP3's reference vectors (Eq. 3, Alg. 1 line 8).

Convention: every objective is **maximised** (HiP3 Appendix A.6). ``a`` dominates ``b`` when ``a >= b`` in every
objective and ``a > b`` in at least one, so identical points never dominate each other. ``points`` arguments are
(n, m) arrays: n points (e.g. policies) with m objectives (e.g. ``(J^r, J^u)``); they must be finite.

Everything is exact and O(n^2 m) in time and memory, which is the right trade for policy pools of ~100 points.
"""

import numpy as np


def _as_points(points: np.ndarray | list, name: str = "points") -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array of shape (n_points, n_objectives), got shape {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return points


def dominates(a: np.ndarray | list, b: np.ndarray | list) -> bool:
    """
    Whether ``a`` Pareto-dominates ``b`` (maximisation): ``a >= b`` everywhere and ``a > b`` somewhere.

    :param a: objective vector of shape (m,).
    :param b: objective vector of shape (m,).
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.ndim != 1 or a.shape != b.shape:
        raise ValueError(f"a and b must be 1-D vectors of the same length, got shapes {a.shape} and {b.shape}")
    return bool(np.all(a >= b) and np.any(a > b))


def domination_matrix(points: np.ndarray | list) -> np.ndarray:
    """
    Pairwise dominance.

    :param points: (n, m) objective values.
    :return: (n, n) bool array whose entry ``[i, j]`` says whether point i dominates point j.
    """
    points = _as_points(points)
    left, right = points[:, None, :], points[None, :, :]
    return np.all(left >= right, axis=2) & np.any(left > right, axis=2)


def non_dominated_mask(points: np.ndarray | list) -> np.ndarray:
    """
    Which points no other point dominates; duplicates of a non-dominated point are all kept.

    :param points: (n, m) objective values.
    :return: (n,) bool mask.
    """
    return np.logical_not(domination_matrix(points).any(axis=0))


def non_dominated(points: np.ndarray | list) -> np.ndarray:
    """
    Indices of the non-dominated points (the first front), in increasing order.

    :param points: (n, m) objective values.
    :return: (k,) int array.
    """
    return np.flatnonzero(non_dominated_mask(points))


def non_dominated_sort(points: np.ndarray | list) -> np.ndarray:
    """
    Pareto rank of every point (Deb et al., 2002): 0 for the non-dominated points, 1 for those that only points of
    rank 0 dominate, and so on. Identical points get the same rank.

    :param points: (n, m) objective values.
    :return: (n,) int array of ranks.
    """
    dominance = domination_matrix(points)
    n_dominating = dominance.sum(axis=0)
    ranks = np.full(len(dominance), -1, dtype=np.int64)
    rank = 0
    current = np.flatnonzero(n_dominating == 0)
    while current.size > 0:
        ranks[current] = rank
        # Removing a front frees exactly the points whose last remaining dominators were in it.
        n_dominating -= dominance[current].sum(axis=0)
        current = np.flatnonzero((n_dominating == 0) & (ranks == -1))
        rank += 1
    return ranks


def fronts(points: np.ndarray | list) -> list[np.ndarray]:
    """
    The successive Pareto fronts.

    :param points: (n, m) objective values.
    :return: one int array of point indices (increasing) per front, best front first.
    """
    ranks = non_dominated_sort(points)
    return [np.flatnonzero(ranks == rank) for rank in range(int(ranks.max(initial=-1)) + 1)]


def _front_crowding(front_points: np.ndarray) -> np.ndarray:
    n_points, n_objectives = front_points.shape
    if n_points <= 2:
        return np.full(n_points, np.inf)
    distance = np.zeros(n_points)
    for objective in range(n_objectives):
        order = np.argsort(front_points[:, objective], kind="stable")
        values = front_points[order, objective]
        distance[order[[0, -1]]] = np.inf
        span = values[-1] - values[0]
        # A constant objective says nothing about spread along it; dividing by its zero span would give NaN.
        if span > 0:
            distance[order[1:-1]] += (values[2:] - values[:-2]) / span
    return distance


def crowding_distance(points: np.ndarray | list) -> np.ndarray:
    """
    NSGA-II crowding distance (Deb et al., 2002), computed within each Pareto front.

    For every objective, the points of a front are sorted by it (stable, so ties keep index order); the two extreme
    points get ``inf`` and each interior point adds the gap between its two neighbours divided by the front's range
    in that objective. Fronts of one or two points are all ``inf``. Duplicates are not merged.

    :param points: (n, m) objective values.
    :return: (n,) float array (larger means less crowded).
    """
    points = _as_points(points)
    distance = np.empty(len(points))
    for front in fronts(points):
        distance[front] = _front_crowding(points[front])
    return distance


def sort_by_rank_and_crowding(points: np.ndarray | list) -> np.ndarray:
    """
    NSGA-II order: Pareto rank ascending, then crowding distance descending; remaining ties keep index order.

    :param points: (n, m) objective values.
    :return: (n,) permutation of the point indices, best first.
    """
    points = _as_points(points)
    # np.lexsort is stable and sorts by its last key first.
    return np.lexsort((-crowding_distance(points), non_dominated_sort(points)))


def top_k(points: np.ndarray | list, k: int) -> np.ndarray:
    """
    The best ``k`` points in the order of :func:`sort_by_rank_and_crowding` (HiP3 Alg. 1 line 13).

    :param points: (n, m) objective values.
    :param k: how many to keep, 1 <= k <= n.
    :return: (k,) int array of point indices, best first.
    """
    points = _as_points(points)
    n_points = len(points)
    if isinstance(k, bool) or not isinstance(k, int | np.integer):
        raise TypeError(f"k must be an integer, got {k!r}")
    if not 1 <= k <= n_points:
        raise ValueError(f"k must be between 1 and the number of points ({n_points}), got k={k}")
    return sort_by_rank_and_crowding(points)[:k]


def hypervolume_2d(points: np.ndarray | list, reference_point: np.ndarray | list) -> float:
    """
    Exact hypervolume (area) of a 2-D maximisation front: the area of the union of the boxes
    ``[reference_point, p]`` over the points. Points that are not strictly better than the reference in both
    objectives contribute nothing; dominated points contribute nothing either.

    :param points: (n, 2) objective values (n may be 0).
    :param reference_point: (2,) lower-left corner of the measured region.
    :return: the area, >= 0.
    """
    points = _as_points(points)
    reference = np.asarray(reference_point, dtype=np.float64)
    if points.shape[1] != 2 or reference.shape != (2,):
        raise ValueError(
            f"hypervolume_2d needs points of shape (n, 2) and a reference point of shape (2,), "
            f"got {points.shape} and {reference.shape}"
        )
    if not np.isfinite(reference).all():
        raise ValueError("reference_point contains NaN or infinite values")
    points = points[np.all(points > reference, axis=1)]
    # Sweep from the largest first objective down: each point adds a strip of width (x - ref_x) for the part of
    # its height above everything already swept.
    points = points[np.lexsort((-points[:, 1], -points[:, 0]))]
    heights = np.maximum.accumulate(np.concatenate(([reference[1]], points[:, 1])))
    return float(np.sum((points[:, 0] - reference[0]) * np.diff(heights)))


def expected_utility(points: np.ndarray | list, weights: np.ndarray | list | None = None, n_weights: int = 100) -> float:
    """
    Expected utility metric (EUM, Zintgraf et al., 2015; as in MORL-Baselines): the mean, over weight vectors w,
    of the best linear utility ``max_p w . p`` the front offers.

    :param points: (n, m) objective values, n >= 1.
    :param weights: (k, m) weight vectors (or one of shape (m,)). By default ``n_weights`` evenly spaced weights
        ``(t, 1 - t)``, ``t = linspace(0, 1, n_weights)``, on the 2-D simplex (requires m = 2).
    :param n_weights: number of default weights, >= 2; ignored when ``weights`` is given.
    :return: the expected utility.
    """
    points = _as_points(points)
    if len(points) == 0:
        raise ValueError("expected_utility needs at least one point")
    if weights is None:
        if points.shape[1] != 2:
            raise ValueError(f"default weights are 2-D; pass weights for {points.shape[1]} objectives")
        if n_weights < 2:
            raise ValueError(f"n_weights must be at least 2, got {n_weights}")
        t = np.linspace(0.0, 1.0, n_weights)
        weights = np.stack([t, 1.0 - t], axis=1)
    weights = _as_points(np.atleast_2d(np.asarray(weights, dtype=np.float64)), name="weights")
    if weights.shape[1] != points.shape[1]:
        raise ValueError(f"weights have {weights.shape[1]} components but points have {points.shape[1]} objectives")
    return float(np.mean(np.max(weights @ points.T, axis=1)))


def cardinality(points: np.ndarray | list) -> int:
    """
    Number of non-dominated points (duplicates counted separately).

    :param points: (n, m) objective values.
    """
    return int(non_dominated_mask(points).sum())


def reference_vectors(n: int, tau_a: float = 0.1, tau_b: float = 0.9) -> np.ndarray:
    """
    HiP3's reference vectors (Eq. 3): ``v_i = (tau_b - (i - 1) tau_c, tau_a + (i - 1) tau_c)`` for i = 1..n with
    ``tau_c = (tau_b - tau_a) / (n - 1)``, evenly spaced from ``(tau_b, tau_a)`` (mostly the first objective) to
    ``(tau_a, tau_b)`` (mostly the second).

    ``n = 1`` (a pool of one policy, as in the "no policy pool" ablation) has no spacing; it returns the midpoint of
    that segment, ``((tau_a + tau_b) / 2, (tau_a + tau_b) / 2)``, i.e. the balanced direction (0.5, 0.5) for the
    defaults, which is also the middle vector for every odd n.

    :param n: number of vectors, >= 1.
    :param tau_a: smallest component, ``0 < tau_a < tau_b``.
    :param tau_b: largest component, ``tau_b < 1``.
    :return: (n, 2) array; row i - 1 is ``v_i``.
    """
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if not 0.0 < tau_a < tau_b < 1.0:
        raise ValueError(f"reference vectors need 0 < tau_a < tau_b < 1, got tau_a={tau_a}, tau_b={tau_b}")
    if n == 1:
        middle = (tau_a + tau_b) / 2.0
        return np.array([[middle, middle]])
    offsets = np.arange(n) * ((tau_b - tau_a) / (n - 1))
    return np.stack([tau_b - offsets, tau_a + offsets], axis=1)


# Neighbour vectors stay at least this far inside the open unit box, so no objective's weight reaches 0 or 1.
_BOX_MARGIN = 1e-6


def _step_inside_box(v: np.ndarray, step: np.ndarray) -> np.ndarray:
    """``v + t * step`` for the largest t in [0, 1] that keeps every component in [margin, 1 - margin]."""
    low, high = _BOX_MARGIN, 1.0 - _BOX_MARGIN
    t = 1.0
    for value, delta in zip(v, step):
        if delta > 0:
            t = min(t, (high - value) / delta)
        elif delta < 0:
            t = min(t, (low - value) / delta)
    return v + max(t, 0.0) * step


def neighbour_vectors(v: np.ndarray | list, epsilon: float | np.ndarray | list = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """
    The perturbed reference vectors ``v+`` and ``v-`` of HiP3's neighbourhood search (Alg. 1 line 8).

    The paper writes ``v± = v ± ε`` with ε a vector. A scalar ``epsilon`` is read as ``ε = (epsilon, -epsilon)``:
    ``v+ = (v1 + epsilon, v2 - epsilon)`` moves weight to the first objective and ``v- = (v1 - epsilon, v2 + epsilon)``
    to the second, as in P3 (Xue et al., 2022), whose public code adds ``(-0.05, +0.05)`` and ``(+0.05, -0.05)`` to
    the unscaled weights. The reference vector is only used through its direction (the cosine constraint), so moving
    along the line ``v1 + v2 = const`` rotates that direction to both sides. Adding the same scalar to both
    components instead would change the angle only slightly and inconsistently: not at all for the balanced vector
    (0.5, 0.5), which would then give two copies of the same constrained problem.

    A length-2 ``epsilon`` is used as the paper's ε vector itself; the sum of the components is preserved exactly
    when ``epsilon[0] + epsilon[1] == 0``. Either way, a step that would leave the open unit box is shortened
    (along the same line, so the sum is still preserved) until every component lies in (0, 1).

    :param v: reference vector of shape (2,) with components in (0, 1).
    :param epsilon: non-negative scalar step, or a (2,) vector ε.
    :return: ``(v_plus, v_minus)``, each of shape (2,).
    """
    v = np.asarray(v, dtype=np.float64)
    if v.shape != (2,) or not np.all((v > 0.0) & (v < 1.0)):
        raise ValueError(f"v must be a vector of shape (2,) with components in (0, 1), got {v!r}")
    epsilon = np.asarray(epsilon, dtype=np.float64)
    if epsilon.ndim == 0:
        if not epsilon >= 0.0:
            raise ValueError(f"a scalar epsilon must be non-negative, got {float(epsilon)}")
        step = np.array([1.0, -1.0]) * epsilon
    elif epsilon.shape == (2,):
        step = epsilon
    else:
        raise ValueError(f"epsilon must be a scalar or a vector of shape (2,), got shape {epsilon.shape}")
    if not np.isfinite(step).all():
        raise ValueError("epsilon contains NaN or infinite values")
    return _step_inside_box(v, step), _step_inside_box(v, -step)
