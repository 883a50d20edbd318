"""``python -m forcerig.rig.cli``: the ``forcerig`` command."""

import sys

from forcerig.rig.cli import main

sys.exit(main())
