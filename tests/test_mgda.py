import numpy as np
import pytest
import torch as th

from sb3_hip3.common.mgda import frank_wolfe_min_norm, min_norm_weights_from_gram


def min_norm_point(vectors, weights):
    return np.asarray(weights) @ np.asarray(vectors, dtype=np.float64)


def test_orthogonal_unit_vectors_weigh_equally():
    np.testing.assert_allclose(frank_wolfe_min_norm(np.array([[1.0, 0.0], [0.0, 1.0]])), [0.5, 0.5])


def test_collinear_vectors_pick_the_shorter():
    np.testing.assert_allclose(frank_wolfe_min_norm(np.array([[1.0, 0.0], [3.0, 0.0]])), [1.0, 0.0])


def test_opposite_vectors_reach_zero_norm():
    vectors = np.array([[1.0, 2.0], [-1.0, -2.0]])
    weights = frank_wolfe_min_norm(vectors)
    np.testing.assert_allclose(weights, [0.5, 0.5])
    np.testing.assert_allclose(min_norm_point(vectors, weights), 0.0, atol=1e-12)


@pytest.mark.parametrize(
    "vectors",
    [np.zeros((2, 3)), np.ones((2, 3)), np.zeros((3, 4)), np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])],
)
def test_degenerate_inputs_give_finite_simplex_weights(vectors):
    weights = frank_wolfe_min_norm(vectors)
    assert np.isfinite(weights).all() and (weights >= 0).all()
    assert weights.sum() == pytest.approx(1.0)
    # A zero vector in the set is itself the min-norm point.
    if not vectors.any(axis=1).all():
        assert np.linalg.norm(min_norm_point(vectors, weights)) == pytest.approx(0.0, abs=1e-9)


def test_three_vectors_with_an_interior_solution():
    # Unit vectors at 120 degrees: the hull contains the origin at equal weights.
    angles = np.deg2rad([90.0, 210.0, 330.0])
    vectors = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    weights = frank_wolfe_min_norm(vectors, max_iter=2000, tol=1e-12)
    np.testing.assert_allclose(weights, [1 / 3, 1 / 3, 1 / 3], atol=1e-3)
    assert np.linalg.norm(min_norm_point(vectors, weights)) < 1e-3


def test_three_vectors_with_the_solution_on_an_edge():
    # (1, 1) is dominated in norm by the segment between e1 and e2, whose midpoint is the answer.
    vectors = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    np.testing.assert_allclose(frank_wolfe_min_norm(vectors), [0.5, 0.5, 0.0], atol=1e-8)


def test_three_vectors_in_three_dimensions():
    # The min-norm point of the triangle e1, e2, e3 is its centroid.
    weights = frank_wolfe_min_norm(np.eye(3), max_iter=2000, tol=1e-12)
    np.testing.assert_allclose(weights, [1 / 3, 1 / 3, 1 / 3], atol=1e-3)


def test_direction_is_an_ascent_direction_for_every_vector():
    rng = np.random.default_rng(0)
    for _ in range(50):
        vectors = rng.normal(size=(3, 10)) + np.array([1.0] + [0.0] * 9)
        weights = frank_wolfe_min_norm(vectors, max_iter=1000, tol=1e-12)
        direction = min_norm_point(vectors, weights)
        # Optimality of the min-norm point: every g_i . d >= ||d||^2 (up to solver tolerance).
        assert (vectors @ direction >= direction @ direction - 1e-4).all()


def test_matches_a_brute_force_search():
    rng = np.random.default_rng(1)
    vectors = rng.normal(size=(3, 4))
    weights = frank_wolfe_min_norm(vectors, max_iter=5000, tol=1e-14)
    grid = np.linspace(0, 1, 201)
    best = min(np.linalg.norm(np.array([a, b, 1 - a - b]) @ vectors) for a in grid for b in grid if a + b <= 1 + 1e-12)
    assert np.linalg.norm(weights @ vectors) <= best + 1e-6


def test_torch_input_returns_a_tensor_on_the_same_device_and_dtype():
    vectors = th.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=th.float32)
    weights = frank_wolfe_min_norm(vectors)
    assert isinstance(weights, th.Tensor) and weights.dtype == th.float32 and weights.device == vectors.device
    th.testing.assert_close(weights, th.tensor([0.5, 0.5]))


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match="non-finite"):
        frank_wolfe_min_norm(np.array([[np.nan, 0.0], [1.0, 0.0]]))
    with pytest.raises(ValueError, match="shape"):
        frank_wolfe_min_norm(np.ones(3))
    with pytest.raises(ValueError, match="square"):
        min_norm_weights_from_gram(np.ones((2, 3)))
