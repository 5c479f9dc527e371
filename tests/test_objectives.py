import numpy as np
import pytest
import torch as th

from sb3_hip3.common.uncertainty import auto_kappa
from sb3_hip3.mosaic.objectives import ObjectiveScale


def test_scale_puts_zero_and_one_at_the_per_step_bounds_held_for_the_horizon():
    scale = ObjectiveScale(reward_bounds=(-2.0, 3.0), utility_bounds=(0.2, 0.7), horizon=10.0)
    # A policy that earns the low bound at every one of H steps is at 0, one that earns the high bound at 1.
    np.testing.assert_allclose(scale.normalize(-2.0 * 10, 0.2 * 10), (0.0, 0.0))
    np.testing.assert_allclose(scale.normalize(3.0 * 10, 0.7 * 10), (1.0, 1.0))
    np.testing.assert_allclose(scale.normalize_per_step(0.5, 0.45), (0.5, 0.5))
    r, u = scale.normalize(th.tensor([5.0]), th.tensor([4.5]))
    assert isinstance(r, th.Tensor) and r.item() == pytest.approx(0.5) and u.item() == pytest.approx(0.5)
    np.testing.assert_allclose((scale.reward_span, scale.utility_span), (5.0, 0.5))


@pytest.mark.parametrize("offset", [-1.0, 0.0, 1.0, 7.5])
def test_scale_from_transitions_is_invariant_to_a_reward_shift(offset):
    rng = np.random.default_rng(0)
    rewards, utilities = rng.uniform(-1, 1, 5000), rng.uniform(0.1, 0.9, 5000)
    terminals = rng.random(5000) < 0.1
    base = ObjectiveScale.from_transitions(rewards, utilities, terminals, gamma=0.99)
    shifted = ObjectiveScale.from_transitions(rewards + offset, utilities, terminals, gamma=0.99)
    returns = np.array([-30.0, 0.0, 12.0])
    # The same policy's return, shifted by offset per step over the horizon, has the same normalized value.
    np.testing.assert_allclose(
        shifted.normalize(returns + offset * shifted.horizon, 3.0)[0], base.normalize(returns, 3.0)[0], rtol=1e-6
    )
    # Termination rate p = 0.1: H = 1 / (1 - 0.99 * 0.9).
    assert base.horizon == pytest.approx(1 / (1 - 0.99 * (1 - terminals.mean())))


def test_scale_horizon_of_one_step_and_never_ending_episodes():
    ones = np.ones(100)
    assert ObjectiveScale.from_transitions(ones, ones, ones, gamma=0.99).horizon == pytest.approx(1.0)
    assert ObjectiveScale.from_transitions(ones, ones, 0 * ones, gamma=0.99).horizon == pytest.approx(100.0)
    # A constant signal has no range: that objective is left unscaled instead of divided by zero.
    assert ObjectiveScale.from_transitions(ones, ones, ones, gamma=0.99).reward_span == 1.0


def test_scale_rejects_bad_input():
    with pytest.raises(ValueError, match="reward_bounds"):
        ObjectiveScale((1.0, -1.0), (0.0, 1.0), 1.0)
    with pytest.raises(ValueError, match="horizon"):
        ObjectiveScale((0.0, 1.0), (0.0, 1.0), 0.5)
    with pytest.raises(ValueError, match="non-finite"):
        ObjectiveScale.from_transitions(np.array([np.nan]), np.array([0.5]), np.array([0.0]), gamma=0.9)
    with pytest.raises(ValueError, match="infinite"):
        ObjectiveScale.from_transitions(np.ones(3), np.ones(3), np.zeros(3), gamma=1.0)


def test_widened_scale_keeps_the_union_and_the_newer_horizon():
    old = ObjectiveScale((-1.0, 1.0), (0.3, 0.6), 10.0)
    new = ObjectiveScale((-0.5, 2.0), (0.1, 0.5), 20.0)
    assert old.widened(new) == ObjectiveScale((-1.0, 2.0), (0.1, 0.6), 20.0)


def test_auto_kappa_puts_the_median_utility_where_asked():
    u = np.random.default_rng(0).gamma(2.0, 0.3, 10_001)
    for target in (0.5, 0.2, 0.8):
        kappa = auto_kappa(u, target)
        assert np.median(np.exp(-u / kappa)) == pytest.approx(target, abs=1e-6)
    # Units of u do not matter: u x 100 gives kappa x 100 and the same u_hat.
    assert auto_kappa(100 * u) == pytest.approx(100 * auto_kappa(u))
    with pytest.raises(ValueError, match="median uncertainty"):
        auto_kappa(np.zeros(10))
    with pytest.raises(ValueError, match="median_utility"):
        auto_kappa(u, 1.5)
