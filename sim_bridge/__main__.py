"""`python -m sim_bridge`: the same as `mars sim`."""

import sys

from flightstack.runtime.threads import limit_blas_threads

limit_blas_threads()  # before numpy loads

from sim_bridge.cli import main  # noqa: E402

sys.exit(main())
