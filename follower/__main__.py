"""`python -m follower --unit I`: the same as `mars follower --unit I`."""

import sys

import flightstack.cli  # noqa: F401  (sets the BLAS thread limits before numpy loads)
from follower.cli import main

sys.exit(main())
