"""
What the benchmark runs (PROTOCOL.md): its methods, cells, tasks and HiP3 ablations, and the job, its unit of work.
"""

from dataclasses import dataclass, field
from typing import Any

from sb3_hip3.common.families import env_family

METHODS = ("hip3", "sac", "mbpo", "mopo_mbpo", "ls_pool", "d3rlpy_calql", "d3rlpy_iql")
#: External peers, run in their own virtual environment (sb3_hip3.peers); they need no world model.
PEER_METHODS = ("d3rlpy_calql", "d3rlpy_iql")
DEFAULT_METHODS = ("hip3", "sac", "mbpo", "mopo_mbpo")
#: Methods that learn online from scratch and never read the dataset: their job in one cell is the same run as in any
#: other cell of the env (same settings, task and seed), so it is computed once and the other cells copy its result
#: (their ``done.json`` names it in ``same_as``).
DATASET_FREE_METHODS = ("sac", "mbpo")
#: The datasets x envs tracked first (PROTOCOL.md).
TRACKED_CELLS = (
    ("Hopper-v4", "random"),
    ("Hopper-v4", "medium-replay"),
    ("HalfCheetah-v4", "random"),
    ("HalfCheetah-v4", "medium-replay"),
)
TASKS = ("same", "novel")
FAMILY_ENV_IDS = {"hopper": "Hopper-v4", "halfcheetah": "HalfCheetah-v4", "walker2d": "Walker2d-v4"}
#: Methods that start online from an offline policy, whose first online steps ``switch.csv`` follows.
SWITCH_METHODS = ("hip3", "mopo_mbpo")
#: Variants per ablation (paper Fig. 4, 5, 11, Tables 9, 10 and psi): name suffix -> HiP3 preset overrides.
ABLATIONS: dict[str, dict[str, dict[str, Any]]] = {
    # The preset's bandit_kwargs are LinUCB's (omega, its learning rate); the other bandits run with their defaults.
    "bandit": {
        "bandit=linucb": {"bandit": "linucb"},
        **{
            f"bandit={name}": {"bandit": name, "bandit_kwargs": "dict()"}
            for name in ("best", "ucb", "ucb_tuned", "exp_weight")
        },
    },
    # With K > 1 the bandit also chooses which kept policy deployment acts with, learned from what the copies earn;
    # "deployed on returns" acts with the policy whose kept side (or deployed copy) earned the most per episode.
    "k": {
        **{f"K={k}": {"n_online_policies": k} for k in (1, 3, 5, 10)},
        "K=3, deployed on returns": {"n_online_policies": 3, "deployment_choice": "returns"},
    },
    # Alg. 1 line 15 in one stage (rollouts cut at topk_horizon) or with a second: the 3 best play 2 whole episodes each.
    "finalists": {
        "finalists=0": {"topk_finalists": 0},
        "finalists=3, 2 episodes": {"topk_finalists": 3, "topk_finalist_episodes": 2},
    },
    "refvec": {f"refvec={n}": {"n_reference_vectors": n} for n in (2, 4, 5)},
    "pool": {"with pool": {}, "without pool": {"n_reference_vectors": 1, "n_online_policies": 1}},
    # Without the kept-policy guard, the warm start and the second stage, which read the online selection's rollouts
    # the others lack.
    "topk": {
        f"topk={method}": {
            "topk_method": method,
            "keep_pool_policies": False,
            "warm_start_bandit": False,
            "topk_finalists": 0,
        }
        for method in ("online", "pareto", "model", "fqe")
    },
    # Alg. 1 line 15's rollouts cut at topk_horizon real steps: the paper block's 100, or mini's 500 (on Hopper a cut
    # at 100 ranks a policy that moves and then falls above one that stays up). On HalfCheetah, which never ends an
    # episode early, the one-stage selection then spends 5,000 of mini's 10,000 real steps.
    "horizon": {f"horizon={h}": {"topk_horizon": h} for h in (100, 500)},
    # Where each reference vector's critics start: at 0 (SB3's initialization, Alg. 2) or at the data's mean returns.
    "critic_start": {"critics from 0": {"critic_init": "zero"}, "critics from the data": {"critic_init": "data"}},
    "psi": {"psi=0.985": {"constraint_threshold": 0.985}, "psi=-0.999": {"constraint_threshold": -0.999}},
    "online": {
        f"online={objective}": {"online_objective": objective} for objective in ("reward", "tradeoff", "tradeoff_start")
    },
    # MOSAIC's ascent step: MGDA's weights as they are (Alg. 2) or at unit weight (MOSAIC's ascent_scale).
    "ascent": {"ascent=mgda": {}, "ascent=unit": {"mosaic_kwargs": "dict(ascent_scale='unit')"}},
    # MOSAIC's critic targets as Alg. 2 has them, or clipped to the returns a policy can earn (bounded_targets; on midi
    # Hopper random 5 of 15 reference vectors' critics otherwise climb past them: critic_divergence-midi.md).
    "targets": {"targets=plain": {}, "targets=bounded": {"mosaic_kwargs": "dict(bounded_targets=True)"}},
    # mini's budget: 10,000 real steps, the decaying anchors released at half of it. The weight anchor (anchor_coef)
    # and the behaviour anchor (TD3+BC's weight 0.4, 1 and 2.5, the weights bench_switch measured at the switch).
    "anchor": {
        "anchor=0": {"anchor_coef": 0.0},
        "anchor=0.5": {"anchor_coef": 0.5},
        "anchor=0.5 to 0 over 5000": {"anchor_coef": 0.5, "anchor_steps": 5000},
        "behaviour=0.4": {"behaviour_anchor": 0.4},
        "behaviour=0.4 to 0 over 5000": {"behaviour_anchor": 0.4, "anchor_steps": 5000},
        "behaviour=1": {"behaviour_anchor": 1.0},
        "behaviour=1 to 0 over 5000": {"behaviour_anchor": 1.0, "anchor_steps": 5000},
        "behaviour=2.5": {"behaviour_anchor": 2.5},
        "behaviour=2.5 to 0 over 5000": {"behaviour_anchor": 2.5, "anchor_steps": 5000},
        # The copy deployed on deterministic test episodes (every 2nd), the kept policy's own measure, over the last
        # 10 or 3 of them: judged on its exploring episodes the anchored copy was deployed at 12 of 89 evaluations.
        "behaviour=2.5, tested every 2": {"behaviour_anchor": 2.5, "deployment_test_every": 2},
        "behaviour=2.5, tested every 2, last 3": {
            "behaviour_anchor": 2.5,
            "deployment_test_every": 2,
            "deployment_window": 3,
        },
    },
    # The online critic: plain SAC (Alg. 1 line 27) or CQL(H)'s penalty on it (CQL's own D4RL weight is 5).
    "critic": {f"critic={name}": {"conservative_coef": coef} for name, coef in (("sac", 0.0), ("cql1", 1.0), ("cql5", 5.0))},
    # Not in the paper: the pool policies kept beside their fine-tuned copies (PEX; deployed until a copy's episodes
    # earn more), the bandit's choice held for 100 real steps and rewarded with their return (Alg. 1 lines 23, 25: one
    # step), and the bandit started from the top-K selection's rollouts (Alg. 1 line 16: a fresh one). On in mini and
    # midi, so Alg. 1 is named in full.
    "arms": {
        "arms=finetuned": {"keep_pool_policies": False, "bandit_horizon": 1, "warm_start_bandit": False},
        "arms=finetuned+pool, held 100, warm": {"keep_pool_policies": True, "bandit_horizon": 100, "warm_start_bandit": True},
    },
    # Alg. 1 line 6: SB3's initialization or P3's behaviour cloning. 10,000 steps: on Hopper medium-replay at 128 units
    # the held-out squared error is within 5 % of its 20,000-step value (25 s on one core; behaviour_cloning.md).
    "init": {"init=sb3": {}, "init=bc": {"bc_steps": 10_000}},
    # Alg. 1 line 6 once more: each vector anew, or every vector branching from one policy trained toward the middle
    # vector with most of the budget (the budget kept: the start's blocks come out of the vectors' global blocks). At
    # midi 140 of the 200 blocks: each vector 8 global and 4 local blocks, so each pool policy's lineage holds 152,000
    # updates against the grid's 40,000 (one vector with the whole budget climbs online, 40,000 do not:
    # midi-ablation-pool/FINDINGS.md). A preset whose vectors have 28 global blocks or fewer (mini's 18) refuses it.
    "start": {"start=own": {}, "start=shared 140": {"shared_start_blocks": 140}},
    # Alg. 1 line 12's snapshots: the last weights, or a Polyak average of the actor over its last ~100 / ~500 steps
    # (one vector's snapshots a block apart differ in real return about as much as the pool: pool_noise.md).
    "snapshot": {
        "snapshot=last": {},
        "snapshot=averaged 0.01": {"snapshot_averaging": 0.01},
        "snapshot=averaged 0.002": {"snapshot_averaging": 0.002},
    },
    # The Dyna engine's model rollouts per refit (every model_train_freq = 1,000 real steps in mini and midi): mini's
    # 5,000 and midi's 10,000 (5 and 10 per real step), or the paper block's 100 per step (50,000 every 500). Not a
    # quantity of run length: it sets how often each model transition is reused by the 5 updates per step.
    "rollouts": {f"rollouts={n}": {"online_rollout_batch_size": n} for n in (5_000, 10_000, 100_000)},
}
#: The methods an ablation runs for (those of ``--methods`` named here; HiP3 where none is), for ablations whose keys
#: other methods read too: the Dyna engine's settings are MBPO's and MOPO + MBPO's as well. Every other ablation runs
#: HiP3 alone.
ABLATION_METHODS: dict[str, tuple[str, ...]] = {"rollouts": ("hip3", "mbpo", "mopo_mbpo")}


@dataclass(frozen=True)
class Job:
    """One unit of work: ``kind`` is ``"dataset"``, ``"ensemble"``, ``"offline"`` or ``"online"``."""

    kind: str
    method: str
    env_id: str
    dataset: str
    seed: int
    task: str = ""
    variant: str = ""
    overrides: tuple[tuple[str, Any], ...] = field(default=())

    @property
    def name(self) -> str:
        parts = [self.kind, self.method, env_family(self.env_id), self.dataset, self.task, self.variant, f"seed{self.seed}"]
        return "-".join(part.replace(" ", "_").replace("=", "") for part in parts if part)
