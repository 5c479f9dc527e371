import numpy as np
import pytest

from sb3_hip3.common.bandits import (
    BANDITS,
    UCB,
    BaseBandit,
    BestPolicy,
    ExpWeight,
    LinUCB,
    PolicyExpansionBandit,
    UCBTuned,
    make_bandit,
)

N_ARMS, CONTEXT_DIM = 3, 5


class LinearTask:
    """Contexts with arbitrary offsets and scales; arm a pays ``W_a . x + c_a`` plus Gaussian noise."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.weights = self.rng.normal(size=(N_ARMS, CONTEXT_DIM))
        self.offsets = 0.1 * self.rng.normal(size=N_ARMS)
        self.context_mean = 3.0 * self.rng.normal(size=CONTEXT_DIM)
        self.context_scale = np.exp(self.rng.normal(size=CONTEXT_DIM))

    def contexts(self, n: int) -> np.ndarray:
        return self.context_mean + self.context_scale * self.rng.normal(size=(n, CONTEXT_DIM))

    def expected_rewards(self, contexts: np.ndarray) -> np.ndarray:
        return contexts @ self.weights.T + self.offsets

    def reward(self, arm: int, context: np.ndarray) -> float:
        return float(context @ self.weights[arm] + self.offsets[arm] + 0.1 * self.rng.normal())


def play(bandit: BaseBandit, task: LinearTask, n_rounds: int) -> None:
    for context in task.contexts(n_rounds):
        arm = bandit.select(context)
        bandit.update(arm, context, task.reward(arm, context))


@pytest.mark.parametrize("normalize_context", [True, False])
def test_linucb_learns_the_context_dependent_best_arm(normalize_context):
    task = LinearTask(seed=0)
    bandit = LinUCB(N_ARMS, CONTEXT_DIM, normalize_context=normalize_context, seed=0)
    play(bandit, task, 2000)
    contexts = task.contexts(1000)
    best = task.expected_rewards(contexts).argmax(axis=1)
    # Every arm is best somewhere, so a single good arm cannot pass.
    assert np.bincount(best, minlength=N_ARMS).min() > 50
    accuracy = np.mean([bandit.select(context) == arm for context, arm in zip(contexts, best)])
    assert accuracy > 0.9


def test_incremental_inverse_matches_the_inverse():
    task = LinearTask(seed=1)
    bandit = LinUCB(N_ARMS, CONTEXT_DIM, omega=0.5, learning_rate=0.3, seed=1)
    play(bandit, task, 3000)
    for arm in range(N_ARMS):
        np.testing.assert_allclose(bandit.A_inv[arm], np.linalg.inv(bandit.A[arm]), rtol=0, atol=1e-8)


def test_learning_rate_is_a_ridge_penalty():
    # theta = (I + gamma X^T X)^-1 gamma X^T r = (I / gamma + X^T X)^-1 X^T r: ridge regression with penalty 1 / gamma.
    rng = np.random.default_rng(2)
    gamma = 0.25
    bandit = LinUCB(1, 2, learning_rate=gamma, normalize_context=False)
    contexts, rewards = rng.normal(size=(50, 2)), rng.normal(size=50)
    for context, reward in zip(contexts, rewards):
        bandit.update(0, context, reward)
    features = np.hstack([contexts, np.ones((50, 1))])
    ridge = np.linalg.solve(np.eye(3) / gamma + features.T @ features, features.T @ rewards)
    np.testing.assert_allclose(bandit.A_inv[0] @ bandit.b[0], ridge, rtol=1e-10)
    np.testing.assert_allclose(bandit.A[0], np.eye(3) + gamma * features.T @ features, rtol=1e-12)


def test_update_normalises_with_the_statistics_select_used():
    rng = np.random.default_rng(3)
    bandit = LinUCB(2, CONTEXT_DIM, seed=3)
    for context in rng.normal(2.0, 3.0, size=(20, CONTEXT_DIM)):
        bandit.update(0, context, 1.0)
    context = rng.normal(2.0, 3.0, size=CONTEXT_DIM)
    features = bandit.features(context[None])[0]
    bandit.probabilities(rng.normal(size=(10, CONTEXT_DIM)))
    bandit.select(context)
    np.testing.assert_array_equal(bandit.features(context[None])[0], features)
    a_before = bandit.A[1].copy()
    bandit.update(1, context, 0.5)
    np.testing.assert_allclose(bandit.A[1] - a_before, np.outer(features, features))
    assert features[-1] == 1.0


def test_untrained_linucb_breaks_ties_at_random():
    bandit = LinUCB(N_ARMS, CONTEXT_DIM, seed=0)
    context = np.ones(CONTEXT_DIM)
    np.testing.assert_allclose(bandit.probabilities(context), np.full(N_ARMS, 1.0 / N_ARMS))
    assert len({bandit.select(context) for _ in range(50)}) == N_ARMS


@pytest.mark.parametrize("normalize_context, scale", [(True, 1e300), (False, 1e12)])
def test_probabilities_are_finite_for_huge_contexts(normalize_context, scale):
    task = LinearTask(seed=4)
    bandit = LinUCB(N_ARMS, CONTEXT_DIM, normalize_context=normalize_context, seed=4)
    play(bandit, task, 100)
    contexts = scale * np.random.default_rng(4).normal(size=(20, CONTEXT_DIM))
    probabilities = bandit.probabilities(contexts)
    assert probabilities.shape == (20, N_ARMS)
    assert np.isfinite(probabilities).all()
    np.testing.assert_allclose(probabilities.sum(axis=1), 1.0)


def test_batched_probabilities_match_single_ones_and_the_argmax():
    task = LinearTask(seed=5)
    bandit = LinUCB(N_ARMS, CONTEXT_DIM, temperature=0.5, seed=5)
    play(bandit, task, 300)
    contexts = task.contexts(30)
    batched = bandit.probabilities(contexts)
    for context, row in zip(contexts, batched):
        np.testing.assert_allclose(bandit.probabilities(context), row, rtol=1e-12)
        assert bandit.select(context) == row.argmax()
    np.testing.assert_allclose(
        batched, np.exp(2 * bandit.scores(contexts)) / np.exp(2 * bandit.scores(contexts)).sum(1)[:, None]
    )


@pytest.mark.parametrize("name", list(BANDITS))
def test_state_dict_round_trip_gives_identical_futures(name):
    task = LinearTask(seed=6)
    bandit = make_bandit(name, N_ARMS, CONTEXT_DIM, seed=6)
    play(bandit, task, 200)
    state = bandit.state_dict()
    assert all(isinstance(value, np.ndarray | int | str | dict) for value in state.values())
    clone = make_bandit(name, N_ARMS, CONTEXT_DIM, seed=123)
    clone.load_state_dict(state)
    assert clone.rng.bit_generator.state == bandit.rng.bit_generator.state
    for array in state.values():
        if isinstance(array, np.ndarray):
            array.fill(0)  # the clone must own copies
    for context in task.contexts(100):
        np.testing.assert_array_equal(clone.probabilities(context), bandit.probabilities(context))
        arm = bandit.select(context)
        assert clone.select(context) == arm
        reward = task.reward(arm, context)
        bandit.update(arm, context, reward)
        clone.update(arm, context, reward)


def test_state_dict_round_trip_reproduces_linucb_tie_breaking():
    bandit = LinUCB(N_ARMS, CONTEXT_DIM, seed=0)
    context = np.ones(CONTEXT_DIM)
    for _ in range(5):
        bandit.select(context)
    clone = LinUCB(N_ARMS, CONTEXT_DIM, seed=1)
    clone.load_state_dict(bandit.state_dict())
    assert [clone.select(context) for _ in range(30)] == [bandit.select(context) for _ in range(30)]


def test_load_state_dict_rejects_other_bandits():
    state = LinUCB(N_ARMS, CONTEXT_DIM).state_dict()
    with pytest.raises(ValueError, match="n_arms"):
        LinUCB(N_ARMS + 1, CONTEXT_DIM).load_state_dict(state)
    with pytest.raises(ValueError, match="class"):
        UCB(N_ARMS, CONTEXT_DIM).load_state_dict(state)


MEANS = np.array([0.2, 0.5, 0.8])


def bernoulli(arm: int, rng: np.random.Generator) -> float:
    return float(rng.random() < MEANS[arm])


def noisy_in_unit_interval(arm: int, rng: np.random.Generator) -> float:
    return float(np.clip(MEANS[arm] + 0.1 * rng.normal(), 0.0, 1.0))


@pytest.mark.parametrize(
    "bandit_class, reward",
    [
        (UCB, bernoulli),
        (UCBTuned, bernoulli),
        (ExpWeight, bernoulli),
        # Greedy can lock onto a lucky first Bernoulli draw by design; with less noise its first estimates rank right.
        (BestPolicy, noisy_in_unit_interval),
        (UCB, noisy_in_unit_interval),
        (UCBTuned, noisy_in_unit_interval),
        (ExpWeight, noisy_in_unit_interval),
    ],
)
def test_context_free_bandits_find_the_best_arm(bandit_class, reward):
    # Separate seeds: two generators in lockstep would correlate the arm drawn with its reward.
    rng = np.random.default_rng(1007)
    bandit = bandit_class(3, 2, seed=7)
    pulls = np.zeros(3, dtype=int)
    for _ in range(2000):
        arm = bandit.select(rng.normal(size=2))
        pulls[arm] += 1
        bandit.update(arm, rng.normal(size=2), reward(arm, rng))
    assert pulls.argmax() == 2 and pulls[2] > 1000
    assert bandit.probabilities(np.zeros(2)).argmax() == 2


def test_deterministic_bandits_have_one_hot_probabilities():
    bandit = UCB(3, 2, seed=0)
    # Untried arms are played first, lowest index first.
    for expected in range(3):
        np.testing.assert_array_equal(bandit.probabilities(np.zeros(2)), np.eye(3)[expected])
        assert bandit.select(np.zeros(2)) == expected
        bandit.update(expected, np.zeros(2), [0.1, 0.9, 0.5][expected])
    probabilities = bandit.probabilities(np.zeros((4, 2)))
    assert probabilities.shape == (4, 3)
    np.testing.assert_array_equal(probabilities, np.tile(np.eye(3)[1], (4, 1)))


def test_exp_weight_mixes_in_uniform_exploration():
    bandit = ExpWeight(3, 2, learning_rate=1.0, mixing=0.3, seed=0)
    for _ in range(50):
        bandit.update(0, np.zeros(2), 1.0)
    probabilities = bandit.probabilities(np.zeros(2))
    np.testing.assert_allclose(probabilities.sum(), 1.0)
    assert probabilities.min() >= 0.1 - 1e-12
    assert probabilities.argmax() == 0


@pytest.mark.parametrize("name", list(BANDITS))
def test_bad_inputs(name):
    bandit = make_bandit(name, N_ARMS, CONTEXT_DIM)
    good = np.zeros(CONTEXT_DIM)
    with pytest.raises(ValueError, match="shape"):
        bandit.select(np.zeros(CONTEXT_DIM + 1))
    with pytest.raises(ValueError, match="shape"):
        bandit.update(0, np.zeros(CONTEXT_DIM - 1), 1.0)
    with pytest.raises(ValueError, match="shape"):
        bandit.probabilities(np.zeros((2, 2, CONTEXT_DIM)))
    with pytest.raises(ValueError, match="NaN"):
        bandit.select(np.full(CONTEXT_DIM, np.nan))
    for arm in (-1, N_ARMS):
        with pytest.raises(ValueError, match="arm must be in"):
            bandit.update(arm, good, 1.0)
    with pytest.raises(TypeError, match="integer"):
        bandit.update(1.0, good, 1.0)
    with pytest.raises(ValueError, match="reward"):
        bandit.update(0, good, np.inf)
    with pytest.raises(ValueError, match="reward"):
        bandit.update(0, good, [1.0])


def test_make_bandit():
    for name, bandit_class in BANDITS.items():
        bandit = make_bandit(name.upper(), N_ARMS, CONTEXT_DIM, seed=0)
        assert type(bandit) is bandit_class
    assert make_bandit("linucb", N_ARMS, CONTEXT_DIM, omega=0.3).omega == 0.3
    with pytest.raises(ValueError, match="linucb, best, ucb, ucb_tuned, exp_weight"):
        make_bandit("thompson", N_ARMS, CONTEXT_DIM)
    # LinUCB's omega is not UCB1's: the error names the stray key and what the bandit takes instead.
    with pytest.raises(ValueError, match="'ucb' takes no argument omega; its arguments are c, seed"):
        make_bandit("ucb", N_ARMS, CONTEXT_DIM, omega=1.0)


@pytest.mark.parametrize(
    "kwargs", [dict(n_arms=0), dict(context_dim=-1), dict(omega=-1.0), dict(learning_rate=0.0), dict(temperature=0.0)]
)
def test_linucb_constructor_validation(kwargs):
    with pytest.raises(ValueError):
        LinUCB(**{"n_arms": N_ARMS, "context_dim": CONTEXT_DIM, **kwargs})


def _expansion(n_policies=2, context_dim=3, **kwargs):
    return PolicyExpansionBandit(LinUCB(n_policies, context_dim, seed=0), **kwargs)


def test_policy_expansion_fine_tunes_with_the_copy_and_deploys_the_kept_policy_until_the_copy_earns_more():
    bandit, context = _expansion(n_policies=2), np.zeros(3)
    bandit.policy_bandit.select = lambda context: 1
    # Arm k is policy k as kept, arm K + k its copy: fine-tuning always acts with the copy.
    assert bandit.select(context) == 3
    bandit.record_return(1, 100.0)
    # Deployed as kept while the copy has no episode, or earned less.
    assert bandit.deployed_sides()[1] == 0
    bandit.record_return(3, 40.0)
    assert bandit.deployed_sides()[1] == 0
    for episode_return in (120.0, 140.0, 160.0):
        bandit.record_return(3, episode_return)
    # The copy's mean (115) passed the kept policy's (100): deployed as the copy, policy 0 still as kept.
    np.testing.assert_array_equal(bandit.deployed_sides(), [0, 1])
    probabilities = bandit.probabilities(context)
    assert probabilities[1] == probabilities[2] == 0.0 and probabilities[3] > 0.0
    # The held choices' rewards teach the policy bandit (either side's, for its policy); episode returns do not.
    assert not bandit.policy_bandit.b.any()
    bandit.update(3, context + 1.0, 5.0)
    bandit.update(1, context + 1.0, 5.0)
    assert np.count_nonzero(bandit.policy_bandit.b[1]) > 0 and not bandit.policy_bandit.b[0].any()
    with pytest.raises(ValueError, match="finite"):
        bandit.record_return(3, float("nan"))


def test_policy_expansion_judges_the_copy_on_its_last_window_episodes():
    bandit = _expansion(n_policies=1, window=3)
    bandit.record_return(0, 10.0)
    for _ in range(5):
        bandit.record_return(1, 2.0)
    np.testing.assert_allclose(bandit.recent_means(), [[10.0, 2.0]])
    # The copy improves: within a window of new episodes, the old ones no longer hold it back.
    for episode_return in (12.0, 12.0):
        bandit.record_return(1, episode_return)
    assert bandit.deployed_sides()[0] == 0
    bandit.record_return(1, 12.0)
    assert bandit.deployed_sides()[0] == 1 and np.allclose(bandit.recent_means(), [[10.0, 12.0]])


def test_policy_expansion_probabilities_split_each_policys_probability_between_its_sides():
    bandit = _expansion(n_policies=3)
    rng = np.random.default_rng(1)
    for _ in range(30):
        arm = int(rng.integers(6))
        bandit.update(arm, rng.normal(size=3), float(rng.normal()))
        bandit.record_return(arm, float(rng.normal()))
    contexts = rng.normal(size=(5, 3))
    probabilities = bandit.probabilities(contexts)
    assert probabilities.shape == (5, 6)
    np.testing.assert_allclose(probabilities[:, :3] + probabilities[:, 3:], bandit.policy_bandit.probabilities(contexts))
    # Each policy has one deployed side.
    assert ((probabilities[:, :3] == 0.0) | (probabilities[:, 3:] == 0.0)).all()


def test_policy_expansion_deployed_on_returns_acts_everywhere_with_the_policy_whose_deployed_side_earned_most():
    bandit, rng = _expansion(n_policies=3, deploy="returns"), np.random.default_rng(3)
    for _ in range(30):
        bandit.update(int(rng.integers(6)), rng.normal(size=3), float(rng.normal()))
    contexts = rng.normal(size=(4, 3))
    # No episode return yet: the policy bandit's choice per state, every policy as kept.
    assert bandit.best_policy() is None
    np.testing.assert_allclose(bandit.probabilities(contexts)[:, :3], bandit.policy_bandit.probabilities(contexts))
    # Kept sides (the selection's rollouts): policy 1 earned most.
    for policy, episode_return in enumerate((50.0, 80.0, 60.0)):
        bandit.record_return(policy, episode_return)
    assert bandit.best_policy() == 1
    np.testing.assert_array_equal(bandit.probabilities(contexts), np.tile(np.eye(6)[1], (4, 1)))
    # Policy 2's copy passes its kept side and policy 1's: policy 2 deployed as its copy, in every state.
    bandit.record_return(5, 90.0)
    assert bandit.best_policy() == 2
    np.testing.assert_array_equal(bandit.probabilities(contexts), np.tile(np.eye(6)[5], (4, 1)))
    # A copy that earns less than its kept side is not deployed, however much more than the others it earns.
    bandit.record_return(3, 45.0)
    assert bandit.deployed_sides()[0] == 0 and bandit.best_policy() == 2
    # Fine-tuning still follows the policy bandit.
    np.testing.assert_array_equal(bandit.policy_probabilities(contexts), bandit.policy_bandit.probabilities(contexts))
    assert bandit.select(contexts[0]) == bandit.policy_bandit.select(contexts[0]) + 3
    # Deployed on the bandit (the default), the same returns leave the choice per state to the policy bandit.
    per_state = _expansion(n_policies=3)
    per_state.load_state_dict(bandit.state_dict())
    np.testing.assert_allclose(
        per_state.probabilities(contexts)[:, :3] + per_state.probabilities(contexts)[:, 3:],
        per_state.policy_bandit.probabilities(contexts),
    )
    with pytest.raises(ValueError, match="deploy"):
        _expansion(deploy="best")


def test_policy_expansion_state_dict_round_trip_gives_identical_futures():
    bandit, rng = _expansion(n_policies=2), np.random.default_rng(2)
    for _ in range(20):
        arm = int(rng.integers(4))
        bandit.update(arm, rng.normal(size=3), float(rng.normal()))
        bandit.record_return(arm, float(rng.normal()))
    restored = _expansion(n_policies=2)
    restored.load_state_dict(bandit.state_dict())
    contexts = rng.normal(size=(10, 3))
    assert [bandit.select(c) for c in contexts] == [restored.select(c) for c in contexts]
    np.testing.assert_array_equal(bandit.probabilities(contexts), restored.probabilities(contexts))
    state = bandit.state_dict()
    del state["policy_bandit"]
    with pytest.raises(ValueError, match="policy_bandit"):
        restored.load_state_dict(state)
    with pytest.raises(ValueError, match="window"):
        _expansion(window=0)
