"""Map environment ids and dataset names to the MuJoCo env family they belong to."""

import re

#: Families whose reference returns, termination functions and novel tasks this package knows.
KNOWN_FAMILIES = ("hopper", "halfcheetah", "walker2d")

_FAMILY_PATTERN = re.compile(r"^(hopper|halfcheetah|walker2d)", re.IGNORECASE)


def env_family(env_id_or_name: str) -> str:
    """
    Return the env family of a gymnasium id, a D4RL dataset name or a family name.

    ``"Hopper-v4"``, ``"HopperNovel-v4"``, ``"hopper-medium-replay-v2"`` and ``"hopper"`` all map to ``"hopper"``;
    ``"HalfCheetah-v4"`` maps to ``"halfcheetah"``.

    :param env_id_or_name: a gymnasium env id, a D4RL/Minari dataset name or a family name.
    :return: one of :data:`KNOWN_FAMILIES`.
    :raises ValueError: if the name belongs to none of them.
    """
    name = env_id_or_name.split("/")[-1].replace("_", "").replace("-", "")
    match = _FAMILY_PATTERN.match(name)
    if match is None:
        raise ValueError(f"Unknown env family for {env_id_or_name!r}: expected one of {', '.join(KNOWN_FAMILIES)}")
    return match.group(1).lower()
