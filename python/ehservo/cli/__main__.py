"""``python -m ehservo.cli``: the same command line as ``python -m ehservo``."""

import sys

from ehservo.cli import main

sys.exit(main())
