"""`python -m collector.flightlog [RUN_DIR | RECORDINGS_DIR] [--print]`: what `make replay` runs."""

import sys

from collector.flightlog.replay import main

sys.exit(main())
