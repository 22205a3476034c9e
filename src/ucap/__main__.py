"""``python -m ucap``: the ``ucap`` command, for an environment whose scripts are not on the PATH."""

import sys

from ucap.cli import main

sys.exit(main())
