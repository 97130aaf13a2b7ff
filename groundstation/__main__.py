"""`python -m groundstation` — the `coopmav` command line."""

import sys

from groundstation.cli import main

sys.exit(main())
