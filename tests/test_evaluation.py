import gymnasium as gym
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor

from sb3_hip3.common.evaluation import EvaluationCallback, evaluation_seed

# Deterministic actions: an episode's return depends only on its start state.
MODEL = SAC("MlpPolicy", "Hopper-v4", policy_kwargs={"net_arch": [8]}, seed=0, device="cpu")
MODEL.set_logger(configure(None, []))


def evaluations(eval_seed, n=3):
    callback = EvaluationCallback(
        Monitor(gym.make("HopperNovel-v4")), "Hopper-v4", eval_freq=1, n_eval_episodes=2, eval_seed=eval_seed
    )
    callback.init_callback(MODEL)
    return [callback.evaluate()["return"] for _ in range(n)]


def test_seeded_evaluations_replay_the_same_episodes():
    seeded = evaluations(evaluation_seed(0))
    # Every evaluation of a run (and of any method with the same seed) plays the same start states ...
    assert seeded[0] == seeded[1] == seeded[2] == evaluations(evaluation_seed(0))[0]
    # ... which another seed, or no seed at all, does not.
    assert evaluations(evaluation_seed(1), n=1)[0] != seeded[0]
    unseeded = evaluations(None)
    assert len(set(unseeded)) == 3
    assert evaluation_seed(None) is None and evaluation_seed(2) != 2
