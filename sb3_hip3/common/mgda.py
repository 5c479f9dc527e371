"""
MGDA's min-norm problem (HiP3 Eq. 5): the point of smallest norm in the convex hull of m gradient vectors.

``min_w || sum_i w_i g_i ||^2  s.t.  w >= 0, sum_i w_i = 1``. Its solution ``d = sum_i w_i g_i`` is either zero (a
Pareto-stationary point) or a direction that increases every objective to first order: ``g_i . d >= ||d||^2`` for
all i (Désidéri, 2012). Two vectors have a closed form; more are solved by Frank-Wolfe with exact line search on
the Gram matrix (Jaggi, 2013; as in Sener & Koltun, 2018), so the cost after the Gram matrix is O(m^2) per iteration.
"""

from typing import TypeVar

import numpy as np
import torch as th

ArrayLike = TypeVar("ArrayLike", np.ndarray, th.Tensor)

# Below this squared distance two vectors count as identical: any convex weight gives the same point.
_DEGENERATE = 1e-12


def _segment_min_norm(aa: float, ab: float, bb: float) -> float:
    """
    Weight ``t`` on ``a`` minimising ``||t a + (1 - t) b||^2`` over ``t`` in [0, 1], from the dot products.

    :param aa: ``a . a``.
    :param ab: ``a . b``.
    :param bb: ``b . b``.
    """
    denominator = aa - 2.0 * ab + bb
    if denominator <= _DEGENERATE:
        return 0.5
    return float(np.clip((bb - ab) / denominator, 0.0, 1.0))


def min_norm_weights_from_gram(gram: np.ndarray, max_iter: int = 250, tol: float = 1e-8) -> np.ndarray:
    """
    Simplex weights of the min-norm point, given the Gram matrix ``G G^T`` of the m vectors.

    :param gram: (m, m) symmetric positive semi-definite matrix of dot products.
    :param max_iter: Frank-Wolfe iterations (m > 2 only).
    :param tol: stop when the weights move less than this (L1) in one iteration.
    :return: weights of shape (m,), non-negative, summing to 1.
    """
    gram = np.asarray(gram, dtype=np.float64)
    m = gram.shape[0]
    if gram.shape != (m, m) or m == 0:
        raise ValueError(f"gram must be a non-empty square matrix, got shape {gram.shape}")
    if not np.isfinite(gram).all():
        raise ValueError("gram contains non-finite values: a gradient is NaN or infinite")
    if m == 1:
        return np.ones(1)
    if m == 2:
        t = _segment_min_norm(gram[0, 0], gram[0, 1], gram[1, 1])
        return np.array([t, 1.0 - t])

    # Start at the best of the pairwise solutions: exact when the optimum lies on an edge, which is common.
    best_norm, weights = np.inf, np.full(m, 1.0 / m)
    for i in range(m):
        for j in range(i + 1, m):
            t = _segment_min_norm(gram[i, i], gram[i, j], gram[j, j])
            norm = t * t * gram[i, i] + 2 * t * (1 - t) * gram[i, j] + (1 - t) ** 2 * gram[j, j]
            if norm < best_norm:
                best_norm, weights = norm, np.zeros(m)
                weights[i], weights[j] = t, 1.0 - t

    for _ in range(max_iter):
        gradient = gram @ weights
        vertex = int(np.argmin(gradient))
        # Exact line search between the current point d = G^T w and the vertex g_vertex.
        dd = float(weights @ gradient)
        dv = float(gradient[vertex])
        vv = float(gram[vertex, vertex])
        step = 1.0 - _segment_min_norm(dd, dv, vv)
        new_weights = (1.0 - step) * weights
        new_weights[vertex] += step
        change = float(np.abs(new_weights - weights).sum())
        weights = new_weights
        if change < tol:
            break
    weights = np.clip(weights, 0.0, None)
    return weights / weights.sum()


def frank_wolfe_min_norm(vectors: ArrayLike, max_iter: int = 250, tol: float = 1e-8) -> ArrayLike:
    """
    Weights ``w`` on the simplex such that ``w @ vectors`` is the min-norm point of the vectors' convex hull.

    :param vectors: (m, d) array or tensor, one (flattened) gradient per row.
    :param max_iter: Frank-Wolfe iterations, used only for m > 2 (m = 2 is closed form).
    :param tol: Frank-Wolfe stopping tolerance on the L1 change of the weights.
    :return: weights of shape (m,), non-negative and summing to 1, of the input's kind (numpy float64, or a torch
        tensor with the input's dtype and device). Identical, opposite or zero vectors give finite weights.
    """
    if isinstance(vectors, th.Tensor):
        if vectors.ndim != 2:
            raise ValueError(f"vectors must have shape (m, d), got {tuple(vectors.shape)}")
        with th.no_grad():
            gram = (vectors.double() @ vectors.double().T).cpu().numpy()
        weights = min_norm_weights_from_gram(gram, max_iter=max_iter, tol=tol)
        return th.as_tensor(weights, dtype=vectors.dtype, device=vectors.device)
    vectors = np.asarray(vectors, dtype=np.float64)
    if vectors.ndim != 2:
        raise ValueError(f"vectors must have shape (m, d), got {vectors.shape}")
    return min_norm_weights_from_gram(vectors @ vectors.T, max_iter=max_iter, tol=tol)
