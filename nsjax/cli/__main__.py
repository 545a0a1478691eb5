"""`python -m nsjax.cli`: the same as the `nsjax` script."""

import sys

from nsjax.cli import main

sys.exit(main())
