"""One BLAS thread per process, set before numpy loads: import this first in an entry point.

BLAS thread pools spin on idle cores: for many small matrices (one stream's features) they
cost more CPU than they save, and the server and batch export parallelise by process instead.
"""
import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
