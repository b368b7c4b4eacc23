"""`python -m leader`: the same as `mars leader`."""

import sys

import flightstack.cli  # noqa: F401  (sets the BLAS thread limits before numpy loads)
from leader.cli import main

sys.exit(main())
