"""python -m mjxevo.run: the command (mjxevo.run.cli)."""

import sys

from mjxevo.run.cli import main

sys.exit(main())
