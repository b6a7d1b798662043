import sys

# First, as `live2d-sync serve` does: live2d_sync.cli limits BLAS to one thread before numpy
# loads. Without it OpenBLAS's idle worker spun on the second core, a whole core of two.
import live2d_sync.cli  # noqa: F401, E402

from .cli import main  # noqa: E402

sys.exit(main())
