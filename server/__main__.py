import sys

# First, as `live2d-sync serve` does: one BLAS thread, set before numpy loads (an idle
# OpenBLAS worker otherwise spins on the second core).
from live2d_sync import blas_threads  # noqa: F401, E402

from .cli import main  # noqa: E402

sys.exit(main())
