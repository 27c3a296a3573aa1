"""``python -m activescrew``: the same command line as ``activescrew``."""

import sys

from activescrew.cli import main

sys.exit(main())
