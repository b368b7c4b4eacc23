"""`python -m follower`: the same as `mars follower`."""

import sys

from flightstack.runtime.threads import limit_blas_threads

limit_blas_threads()  # before numpy loads

from follower.cli import main  # noqa: E402

sys.exit(main())
