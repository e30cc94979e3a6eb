"""``python -m hcci_mpc.cli.main``: the same as the ``hcci-mpc`` command."""

import sys

from hcci_mpc.cli.main import main

sys.exit(main())
