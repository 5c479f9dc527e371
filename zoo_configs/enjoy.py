"""
rl-zoo3's ``enjoy.py`` with this package's algorithms known, to watch or score a run that ``zoo_configs/train.py`` made:

    python zoo_configs/enjoy.py --algo mosaic --env sb3_hip3/ModelEnv-v0 -f logs --exp-id 1 -n 1000 --no-render

Every rl-zoo3 enjoy option works as in ``python -m rl_zoo3.enjoy``; the run folder's ``config.yml`` (with the model
env's kwargs) rebuilds the env. Importing ``sb3_hip3`` registers the novel-task envs and ``sb3_hip3/ModelEnv-v0``.
"""

import rl_zoo3.enjoy
from train import register_algorithms


def main() -> None:
    register_algorithms()
    rl_zoo3.enjoy.enjoy()


if __name__ == "__main__":
    main()
