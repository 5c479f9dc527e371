"""
Novel-task variants of the v4 MuJoCo envs (HiP3 paper, Appendix A.9), registered with gymnasium on import.

Because importing this package registers the ids, ``gym.make("sb3_hip3.envs:HopperNovel-v4")`` works in a process that
has not imported ``sb3_hip3`` yet (e.g. a ``SubprocVecEnv`` worker started with ``forkserver`` or ``spawn``).
"""

from sb3_hip3.envs.novel import (
    NOVEL_ENV_IDS,
    NOVEL_TASK_KWARGS,
    HalfCheetahNovelEnv,
    HopperNovelEnv,
    Walker2dNovelEnv,
    novel_env_id,
)
from sb3_hip3.envs.registration import register_novel_envs

register_novel_envs()

__all__ = [
    "NOVEL_ENV_IDS",
    "NOVEL_TASK_KWARGS",
    "HalfCheetahNovelEnv",
    "HopperNovelEnv",
    "Walker2dNovelEnv",
    "novel_env_id",
    "register_novel_envs",
]
