"""
Novel-task variants of the gymnasium v4 MuJoCo locomotion envs (HiP3 paper, Appendix A.9).

Each novel env is the v4 env with different physics and reward weights, so that a policy pre-trained on data of the
original ("same") task has to adapt online:

- gravity: z component of ``model.opt.gravity`` -9.81 -> -11.5 m/s^2,
- every geom's friction multiplied by 1.2,
- forward-reward weight 1.0 -> 0.85,
- control-cost weight -> 0.2 (originals: 1e-3 for Hopper and Walker2d, 0.1 for HalfCheetah),
- reset noise scale 0.1 / 0.2 / 0.05 (Hopper / HalfCheetah / Walker2d; originals 5e-3 / 0.1 / 5e-3).

Every knob is a constructor keyword argument (``gym.make("HopperNovel-v4", gravity=-9.81)``), so each change can be
studied on its own; all other keyword arguments go to the v4 env unchanged. Observation and action spaces, health checks
and termination are exactly those of the v4 env.
"""

import math
from typing import Any

import mujoco
from gymnasium import utils
from gymnasium.envs.mujoco import MujocoEnv
from gymnasium.envs.mujoco.half_cheetah_v4 import HalfCheetahEnv
from gymnasium.envs.mujoco.hopper_v4 import HopperEnv
from gymnasium.envs.mujoco.walker2d_v4 import Walker2dEnv

NOVEL_GRAVITY = -11.5
NOVEL_FRICTION_SCALE = 1.2
NOVEL_FORWARD_REWARD_WEIGHT = 0.85
NOVEL_CTRL_COST_WEIGHT = 0.2
_NOVEL_RESET_NOISE_SCALE = {"hopper": 0.1, "halfcheetah": 0.2, "walker2d": 0.05}

#: The novel task's constructor keyword arguments per env family (the defaults of the novel env classes).
#: Gravity in m/s^2 (z component), the others dimensionless. Treat it as read-only.
NOVEL_TASK_KWARGS: dict[str, dict[str, float]] = {
    family: {
        "gravity": NOVEL_GRAVITY,
        "friction_scale": NOVEL_FRICTION_SCALE,
        "forward_reward_weight": NOVEL_FORWARD_REWARD_WEIGHT,
        "ctrl_cost_weight": NOVEL_CTRL_COST_WEIGHT,
        "reset_noise_scale": reset_noise_scale,
    }
    for family, reset_noise_scale in _NOVEL_RESET_NOISE_SCALE.items()
}

#: Original ("same task") gymnasium id -> its novel-task id.
NOVEL_ENV_IDS: dict[str, str] = {
    "Hopper-v4": "HopperNovel-v4",
    "HalfCheetah-v4": "HalfCheetahNovel-v4",
    "Walker2d-v4": "Walker2dNovel-v4",
}


def novel_env_id(env_id: str) -> str:
    """
    Return the novel-task gymnasium id of an original v4 env id: ``"Hopper-v4"`` -> ``"HopperNovel-v4"``.

    A novel-task id is returned unchanged, so callers may pass either task of a pair.

    :param env_id: ``"Hopper-v4"``, ``"HalfCheetah-v4"`` or ``"Walker2d-v4"`` (or one of the novel ids).
    :return: the registered novel-task id.
    :raises ValueError: for any other id (e.g. the v5 envs, which have no novel variant).
    """
    if env_id in NOVEL_ENV_IDS.values():
        return env_id
    try:
        return NOVEL_ENV_IDS[env_id]
    except KeyError:
        raise ValueError(f"No novel task for env id {env_id!r}: expected one of {', '.join(NOVEL_ENV_IDS)}") from None


class NovelMujocoEnv(MujocoEnv):
    """
    The novel task on top of a v4 env: one constructor for the three families, which differ only in the v4 env they
    extend (the next class in their MRO) and in their default reset noise (``family``).

    Gravity and geom friction are changed on the MuJoCo model right where the v4 env loads it, so every consumer of
    ``self.model`` (simulation, renderer) sees the novel physics from the start; ``reset()`` only resets ``mjData``,
    so the changes persist across episodes.

    :param gravity: z component of the gravity vector (m/s^2); the v4 envs have -9.81.
    :param friction_scale: factor applied to every geom's friction coefficients (all three columns).
    :param forward_reward_weight: weight of the forward velocity (m/s) in the reward; the v4 envs have 1.0.
    :param ctrl_cost_weight: weight of ``sum(action**2)`` in the cost; Hopper-v4 and Walker2d-v4 have 1e-3,
        HalfCheetah-v4 0.1.
    :param reset_noise_scale: the v4 env's reset noise (Hopper, Walker2d: half-width of the uniform noise on ``qpos``
        and ``qvel``; HalfCheetah: that on ``qpos`` and the std of the Gaussian one on ``qvel``); ``None``: the novel
        task's value for the family (originals 5e-3 / 0.1 / 5e-3).
    :param kwargs: any other keyword argument of the v4 env / ``MujocoEnv`` (``render_mode``, health ranges ...).
    """

    #: The env family, whose novel-task reset noise is the default.
    family: str
    gravity: float
    friction_scale: float

    def __init__(
        self,
        gravity: float = NOVEL_GRAVITY,
        friction_scale: float = NOVEL_FRICTION_SCALE,
        forward_reward_weight: float = NOVEL_FORWARD_REWARD_WEIGHT,
        ctrl_cost_weight: float = NOVEL_CTRL_COST_WEIGHT,
        reset_noise_scale: float | None = None,
        **kwargs: Any,
    ) -> None:
        if not math.isfinite(gravity):
            raise ValueError(f"gravity must be finite, got {gravity}")
        if not (math.isfinite(friction_scale) and friction_scale >= 0.0):
            raise ValueError(f"friction_scale must be finite and non-negative, got {friction_scale}")
        self.gravity = float(gravity)
        self.friction_scale = float(friction_scale)
        if reset_noise_scale is None:
            reset_noise_scale = _NOVEL_RESET_NOISE_SCALE[self.family]
        # The v4 env's constructor, next in the MRO of the concrete classes (mypy only sees MujocoEnv here).
        super().__init__(  # type: ignore[call-arg]
            forward_reward_weight=forward_reward_weight,
            ctrl_cost_weight=ctrl_cost_weight,
            reset_noise_scale=reset_noise_scale,
            **kwargs,
        )
        # The v4 env records its own positional arguments for pickling, which would rebuild this class without the
        # dynamics knobs; record this constructor's arguments instead.
        utils.EzPickle.__init__(
            self,  # type: ignore[arg-type]
            gravity=gravity,
            friction_scale=friction_scale,
            forward_reward_weight=forward_reward_weight,
            ctrl_cost_weight=ctrl_cost_weight,
            reset_noise_scale=reset_noise_scale,
            **kwargs,
        )

    def _initialize_simulation(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        model, data = super()._initialize_simulation()
        model.opt.gravity[2] = self.gravity
        # All three columns (sliding, torsional, rolling) are scaled: "every geom friction x1.2" read literally.
        # In these models every contact has condim <= 3, where MuJoCo uses only the sliding coefficient, so
        # this is physically the same as scaling the sliding column alone.
        model.geom_friction[:] *= self.friction_scale
        # mjData caches nothing derived from gravity or friction before the first step, so it needs no rebuild.
        return model, data


class HopperNovelEnv(NovelMujocoEnv, HopperEnv):
    """``Hopper-v4`` with the novel task's physics and reward weights (Appendix A.9); arguments: :class:`NovelMujocoEnv`."""

    family = "hopper"


class HalfCheetahNovelEnv(NovelMujocoEnv, HalfCheetahEnv):
    """``HalfCheetah-v4`` with the novel task's physics and reward weights; arguments: :class:`NovelMujocoEnv`."""

    family = "halfcheetah"


class Walker2dNovelEnv(NovelMujocoEnv, Walker2dEnv):
    """``Walker2d-v4`` with the novel task's physics and reward weights; arguments: :class:`NovelMujocoEnv`."""

    family = "walker2d"
