"""``python -m ehservo``: the same command line as the ``ehservo`` script."""

import sys

from ehservo.cli import main

sys.exit(main())
