"""`python -m planner plan MISSION.yaml -o plan.json --plot DIR` (see `planner.cli`)."""

import sys

from planner.cli import main

sys.exit(main())
