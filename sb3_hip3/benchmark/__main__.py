"""``python -m sb3_hip3.benchmark``."""

import sys

from sb3_hip3.benchmark.cli import main

sys.exit(main())
