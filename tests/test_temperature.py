import math

import pytest
import torch as th

from sb3_hip3.common.temperature import cap_entropy_coefficient


def test_cap_binds_after_every_step_and_leaves_smaller_values_alone():
    log_alpha = th.tensor([math.log(3.0)], requires_grad=True)
    optimizer = th.optim.Adam([log_alpha], lr=0.1)
    cap_entropy_coefficient(optimizer, log_alpha, 1.0)
    assert log_alpha.item() == pytest.approx(0.0)
    for _ in range(20):
        optimizer.zero_grad()
        (-log_alpha).sum().backward()  # always pushes alpha up
        optimizer.step()
        assert log_alpha.item() <= 1e-7
    for _ in range(20):
        optimizer.zero_grad()
        log_alpha.sum().backward()  # pushes alpha down: the cap does not interfere
        optimizer.step()
    assert th.exp(log_alpha).item() < 0.5


def test_cap_must_be_positive():
    log_alpha = th.zeros(1, requires_grad=True)
    with pytest.raises(ValueError, match="positive"):
        cap_entropy_coefficient(th.optim.Adam([log_alpha]), log_alpha, 0.0)
