"""`python -m groundstation` — the `coopmav` command line."""

import sys

from groundstation.cli import main

if __name__ == "__main__":  # not when a spawned child (sitl_mock.process) imports it
    sys.exit(main())
