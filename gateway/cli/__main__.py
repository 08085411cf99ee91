"""`python -m gateway.cli`: the cellsync command."""

import sys

from gateway.cli.main import main

sys.exit(main())
