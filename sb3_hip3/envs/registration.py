"""Gymnasium registration of the novel-task envs."""

import gymnasium as gym

#: Novel-task gymnasium id -> entry point; a string, so registering imports no MuJoCo code.
_ENTRY_POINTS = {
    "HopperNovel-v4": "sb3_hip3.envs.novel:HopperNovelEnv",
    "HalfCheetahNovel-v4": "sb3_hip3.envs.novel:HalfCheetahNovelEnv",
    "Walker2dNovel-v4": "sb3_hip3.envs.novel:Walker2dNovelEnv",
}


def register_novel_envs() -> None:
    """
    Register ``HopperNovel-v4``, ``HalfCheetahNovel-v4`` and ``Walker2dNovel-v4`` with gymnasium.

    Each has ``max_episode_steps=1000`` like its v4 original. Ids already in the registry are left alone, so calling this
    again (or after another import registered them) is a no-op and does not trigger gymnasium's re-registration warning.
    """
    for env_id, entry_point in _ENTRY_POINTS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=1000)
