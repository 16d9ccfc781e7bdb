"""``python -m posekit_cli``."""

import sys

from posekit_cli.main import main

sys.exit(main())
