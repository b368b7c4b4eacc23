"""`python -m leader`: the same as `mars leader`."""

import sys

from flightstack.runtime.threads import limit_blas_threads

limit_blas_threads()  # before numpy loads

from leader.cli import main  # noqa: E402

sys.exit(main())
