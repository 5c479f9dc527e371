import math

import pytest
import torch as th

from sb3_hip3.common.temperature import cap_entropy_coefficient, fix_temperature_learning_rate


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


def test_temperature_rate_holds_whatever_sac_sets_and_bounds_the_drift():
    from stable_baselines3 import SAC

    def log_alpha_drift(rate):
        sac = SAC("MlpPolicy", "Pendulum-v1", learning_starts=50, batch_size=32, seed=0, device="cpu",
                  policy_kwargs={"net_arch": [16, 16]})  # fmt: skip
        if rate is not None:
            fix_temperature_learning_rate(sac.ent_coef_optimizer, rate)
        start = sac.log_ent_coef.item()
        sac.learn(150)  # 100 updates, each after SAC has set every optimizer's rate to its own 3e-4
        return abs(sac.log_ent_coef.item() - start), sac.ent_coef_optimizer.param_groups[0]["lr"]

    default, _ = log_alpha_drift(None)
    fast, rate = log_alpha_drift(0.01)
    # Adam moves log alpha by at most about its rate per update.
    assert default <= 100 * 3e-4 * 1.05
    assert rate == 0.01 and 0.5 <= fast <= 100 * 0.01 * 1.05


def test_temperature_rate_must_be_positive():
    log_alpha = th.zeros(1, requires_grad=True)
    with pytest.raises(ValueError, match="positive"):
        fix_temperature_learning_rate(th.optim.Adam([log_alpha]), -1e-3)
