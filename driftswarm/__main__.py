"""``python -m driftswarm``: the ``driftswarm`` command."""

import sys

from driftswarm.deploy.cli import main

sys.exit(main())
