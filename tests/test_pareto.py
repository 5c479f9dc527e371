import numpy as np
import pytest

from sb3_hip3.common.pareto import (
    cardinality,
    crowding_distance,
    dominates,
    domination_matrix,
    expected_utility,
    fronts,
    hypervolume_2d,
    neighbour_vectors,
    non_dominated,
    non_dominated_mask,
    non_dominated_sort,
    reference_vectors,
    sort_by_rank_and_crowding,
    top_k,
)

# Three fronts: {(1,3), (2,2), (3,1), duplicate (2,2)}, {(1,1), (0,3)}, {(0.5,0.5)}.
LAYERED = np.array([[1.0, 3.0], [2.0, 2.0], [3.0, 1.0], [1.0, 1.0], [0.5, 0.5], [2.0, 2.0], [0.0, 3.0]])
# One front of four points plus one dominated point; crowding of the front worked out by hand in the tests.
FRONT_AND_ONE = np.array([[0.0, 4.0], [1.0, 2.0], [3.0, 1.0], [4.0, 0.0], [0.5, 0.5]])


def test_dominance_needs_one_strict_improvement():
    assert dominates([1.0, 2.0], [1.0, 1.0])
    assert dominates([2.0, 2.0], [1.0, 1.0])
    assert not dominates([1.0, 1.0], [1.0, 2.0])
    assert not dominates([1.0, 1.0], [1.0, 1.0])
    assert not dominates([2.0, 1.0], [1.0, 2.0]) and not dominates([1.0, 2.0], [2.0, 1.0])


def test_dominance_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="same length"):
        dominates([1.0, 2.0], [1.0, 2.0, 3.0])


def test_domination_matrix_matches_pairwise_dominates():
    matrix = domination_matrix(LAYERED)
    assert matrix.shape == (7, 7) and matrix.dtype == bool
    for i in range(7):
        for j in range(7):
            assert matrix[i, j] == dominates(LAYERED[i], LAYERED[j])
    assert not matrix.diagonal().any()


def test_identical_points_are_both_kept():
    points = [[1.0, 1.0], [1.0, 1.0], [0.0, 0.0]]
    np.testing.assert_array_equal(non_dominated_mask(points), [True, True, False])
    np.testing.assert_array_equal(non_dominated(points), [0, 1])


def test_ranks_and_fronts_of_a_hand_made_set():
    np.testing.assert_array_equal(non_dominated_sort(LAYERED), [0, 0, 0, 1, 2, 0, 1])
    layers = fronts(LAYERED)
    assert len(layers) == 3
    for layer, expected in zip(layers, [[0, 1, 2, 5], [3, 6], [4]]):
        np.testing.assert_array_equal(layer, expected)
    np.testing.assert_array_equal(non_dominated(LAYERED), [0, 1, 2, 5])
    assert cardinality(LAYERED) == 4


def test_sort_of_empty_and_single_point_sets():
    assert non_dominated_sort(np.empty((0, 2))).shape == (0,)
    assert fronts(np.empty((0, 2))) == []
    np.testing.assert_array_equal(non_dominated_sort([[1.0, 2.0]]), [0])


def test_points_must_be_a_finite_matrix():
    with pytest.raises(ValueError, match="2-D"):
        non_dominated_sort([1.0, 2.0])
    with pytest.raises(ValueError, match="NaN"):
        non_dominated_sort([[1.0, np.nan]])


def test_crowding_distance_by_hand():
    # Objective 1 spans 4: interior gaps (3 - 0) / 4 and (4 - 1) / 4. Objective 2 spans 4: gaps (4 - 1) / 4 for (1, 2)
    # and (2 - 0) / 4 for (3, 1). Extremes are infinite; the dominated point is alone in its front.
    np.testing.assert_allclose(crowding_distance(FRONT_AND_ONE), [np.inf, 1.5, 1.25, np.inf, np.inf])


def test_crowding_distance_is_computed_within_each_front():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(40, 2))
    distance = crowding_distance(points)
    for front in fronts(points):
        np.testing.assert_array_equal(distance[front], crowding_distance(points[front]))


def test_small_fronts_and_constant_objectives():
    np.testing.assert_array_equal(crowding_distance([[1.0, 2.0], [2.0, 1.0]]), [np.inf, np.inf])
    # Three points equal in both objectives: the stable sort makes the first and last index the extremes.
    np.testing.assert_array_equal(crowding_distance([[1.0, 1.0]] * 3), [np.inf, 0.0, np.inf])


def test_sort_by_rank_then_crowding():
    # Front 0 crowding [inf, 1.5, 1.25, inf]: the two extremes in index order, then 1.5, then 1.25, then front 1.
    np.testing.assert_array_equal(sort_by_rank_and_crowding(FRONT_AND_ONE), [0, 3, 1, 2, 4])


def test_top_k():
    np.testing.assert_array_equal(top_k(FRONT_AND_ONE, 3), [0, 3, 1])
    np.testing.assert_array_equal(top_k(FRONT_AND_ONE, 5), [0, 3, 1, 2, 4])
    np.testing.assert_array_equal(top_k(LAYERED, 5)[:4], [0, 2, 1, 5])


@pytest.mark.parametrize("k", [0, -1, 6])
def test_top_k_rejects_k_out_of_range(k):
    with pytest.raises(ValueError, match=r"between 1 and the number of points \(5\)"):
        top_k(FRONT_AND_ONE, k)


def test_top_k_rejects_non_integer_k():
    with pytest.raises(TypeError, match="integer"):
        top_k(FRONT_AND_ONE, 2.0)


def test_hypervolume_by_hand():
    origin = [0.0, 0.0]
    assert hypervolume_2d([[2.0, 3.0]], origin) == 6.0
    assert hypervolume_2d([[2.0, 3.0]], [1.0, 1.0]) == 2.0
    assert hypervolume_2d([[1.0, 3.0], [3.0, 1.0]], origin) == 5.0
    assert hypervolume_2d([[1.0, 3.0], [2.0, 2.0], [3.0, 1.0]], origin) == 6.0
    # Dominated and duplicated points add nothing; neither does the input order.
    assert hypervolume_2d([[1.0, 1.0], [3.0, 1.0], [2.0, 2.0], [1.0, 3.0], [2.0, 2.0]], origin) == 6.0


def test_points_not_better_than_the_reference_add_nothing():
    origin = [0.0, 0.0]
    assert hypervolume_2d([[-1.0, 5.0]], origin) == 0.0
    assert hypervolume_2d([[0.0, 5.0], [5.0, 0.0]], origin) == 0.0
    assert hypervolume_2d([[-1.0, 5.0], [2.0, 2.0], [5.0, -3.0]], origin) == 4.0
    assert hypervolume_2d(np.empty((0, 2)), origin) == 0.0


def test_hypervolume_needs_two_objectives():
    with pytest.raises(ValueError, match=r"\(n, 2\)"):
        hypervolume_2d([[1.0, 2.0, 3.0]], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"\(2,\)"):
        hypervolume_2d([[1.0, 2.0]], [0.0, 0.0, 0.0])


def _random_fronts(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    # Rounded values give ties in single objectives and duplicate points, the cases sorting code gets wrong.
    return np.round(rng.normal(size=(60, 2)), 1)


@pytest.mark.parametrize("seed", range(5))
def test_agrees_with_moocore(seed):
    moocore = pytest.importorskip("moocore")
    points = _random_fronts(seed)
    reference = np.array([-1.0, -1.5])
    # moocore minimises: negate points and reference.
    assert hypervolume_2d(points, reference) == pytest.approx(moocore.hypervolume(-points, ref=-reference), rel=1e-12)
    np.testing.assert_array_equal(non_dominated_sort(points), moocore.pareto_rank(-points))
    np.testing.assert_array_equal(non_dominated_mask(points), moocore.is_nondominated(-points, keep_weakly=True))


def test_expected_utility():
    points = [[1.0, 0.0], [0.0, 1.0]]
    weights = [[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]]
    assert expected_utility(points, weights) == pytest.approx((1.0 + 1.0 + 0.5) / 3)
    # One point: the mean of 2 t + 4 (1 - t) over evenly spaced t in [0, 1] is 3.
    assert expected_utility([[2.0, 4.0]]) == pytest.approx(3.0)
    assert expected_utility([[2.0, 4.0]], n_weights=2) == pytest.approx(3.0)
    assert expected_utility([[2.0, 4.0]], weights=[0.25, 0.75]) == pytest.approx(3.5)
    # A dominated point never changes the utility.
    assert expected_utility([[2.0, 4.0], [1.0, 1.0]]) == expected_utility([[2.0, 4.0]])


def test_expected_utility_errors():
    with pytest.raises(ValueError, match="components"):
        expected_utility([[1.0, 2.0]], weights=[[1.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="pass weights"):
        expected_utility([[1.0, 2.0, 3.0]])
    with pytest.raises(ValueError, match="at least one point"):
        expected_utility(np.empty((0, 2)))


def test_reference_vectors_match_eq3():
    np.testing.assert_allclose(
        reference_vectors(5), [[0.9, 0.1], [0.7, 0.3], [0.5, 0.5], [0.3, 0.7], [0.1, 0.9]], rtol=0, atol=1e-15
    )
    n, tau_a, tau_b = 4, 0.2, 0.7
    tau_c = (tau_b - tau_a) / (n - 1)
    expected = [[tau_b - (i - 1) * tau_c, tau_a + (i - 1) * tau_c] for i in range(1, n + 1)]
    np.testing.assert_allclose(reference_vectors(n, tau_a, tau_b), expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(reference_vectors(2), [[0.9, 0.1], [0.1, 0.9]])


def test_single_reference_vector_is_the_midpoint():
    np.testing.assert_allclose(reference_vectors(1), [[0.5, 0.5]])
    np.testing.assert_allclose(reference_vectors(1, 0.2, 0.4), [[0.3, 0.3]])


@pytest.mark.parametrize("n, tau_a, tau_b", [(0, 0.1, 0.9), (5, 0.0, 0.9), (5, 0.9, 0.1), (5, 0.5, 0.5), (5, 0.1, 1.0)])
def test_reference_vectors_validation(n, tau_a, tau_b):
    with pytest.raises(ValueError):
        reference_vectors(n, tau_a, tau_b)


def test_neighbours_rotate_on_the_simplex():
    v_plus, v_minus = neighbour_vectors([0.5, 0.5])
    np.testing.assert_allclose(v_plus, [0.55, 0.45])
    np.testing.assert_allclose(v_minus, [0.45, 0.55])
    for v in reference_vectors(5):
        v_plus, v_minus = neighbour_vectors(v, 0.05)
        np.testing.assert_allclose([v_plus.sum(), v_minus.sum()], v.sum())
        # v+ leans toward the first objective, v- toward the second.
        angle = np.arctan2(v[1], v[0])
        assert np.arctan2(v_plus[1], v_plus[0]) < angle < np.arctan2(v_minus[1], v_minus[0])


def test_neighbours_stay_inside_the_unit_box():
    v_plus, v_minus = neighbour_vectors([0.97, 0.03], 0.05)
    assert np.all((v_plus > 0.0) & (v_plus < 1.0))
    assert v_plus.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(v_minus, [0.92, 0.08])


def test_vector_epsilon_is_the_papers_epsilon():
    for v in ([0.5, 0.5], [0.3, 0.7]):
        for got, want in zip(neighbour_vectors(v, [0.05, -0.05]), neighbour_vectors(v, 0.05)):
            np.testing.assert_allclose(got, want)
    v_plus, v_minus = neighbour_vectors([0.5, 0.5], [0.01, 0.02])
    np.testing.assert_allclose(v_plus, [0.51, 0.52])
    np.testing.assert_allclose(v_minus, [0.49, 0.48])
    np.testing.assert_allclose(neighbour_vectors([0.5, 0.5], 0.0), [[0.5, 0.5], [0.5, 0.5]])


@pytest.mark.parametrize(
    "v, epsilon", [([0.5, 0.5], -0.05), ([0.5, 0.5], [0.1, 0.1, 0.1]), ([1.0, 0.5], 0.05), ([0.2, 0.3, 0.5], 0.05)]
)
def test_neighbour_validation(v, epsilon):
    with pytest.raises(ValueError):
        neighbour_vectors(v, epsilon)
