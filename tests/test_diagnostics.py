import numpy as np
import pytest

from sb3_hip3.envs.tradeoff import OneStepTradeoffEnv
from sb3_hip3.hip3.diagnostics import critic_at_start
from sb3_hip3.mosaic import MOSAIC


def test_critic_at_start_compares_the_critic_with_the_real_return():
    # One step per episode, reward a: the real (discounted) return is the deterministic action, which a converged
    # Q_r(s0, pi(s0)) must match.
    env = OneStepTradeoffEnv()
    model = MOSAIC(
        "MlpPolicy", env, reference_vector=(0.9, 0.1), gamma=0.0, reward_bounds=(-1.0, 1.0), utility_bounds=(0.0, 1.0),
        horizon=1.0, learning_starts=64, batch_size=64, ent_coef="auto_0.1", policy_kwargs={"net_arch": [32, 32]},
        seed=0, device="cpu",
    )  # fmt: skip
    model.learn(1000)
    action = float(model.predict(np.zeros(1, dtype=np.float32), deterministic=True)[0][0])
    result = critic_at_start(model, env, n_episodes=3, gamma=0.99, seed=0)
    assert result["real_return"] == pytest.approx(action, abs=1e-6)
    assert result["discounted_return"] == pytest.approx(action, abs=1e-6)
    assert result["q_r_s0"] == pytest.approx(action, abs=0.05)
