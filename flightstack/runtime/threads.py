"""BLAS thread limits for the processes of a flight; call before numpy is imported.

The control loop multiplies small matrices: BLAS threads only spin and steal the cores the other
processes of a flight need. An explicit setting in the environment wins. This module imports
nothing but ``os``, so importing it does not load numpy.
"""

from __future__ import annotations

import os

_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def limit_blas_threads() -> None:
    for var in _VARIABLES:
        os.environ.setdefault(var, "1")
