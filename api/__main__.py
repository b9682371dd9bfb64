"""``python -m driftswarm``: the ``driftswarm`` command."""

import sys

from driftswarm.cli.main import main

sys.exit(main())
