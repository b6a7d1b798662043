"""What machine a benchmark ran on, so that tables from different days can be compared.

Speed figures mean little without the processor and its arithmetic rate beside them: the same
code reads very different real-time factors on different machines (see docs/experiments.md,
export speed).
"""
import os
import platform
import time

import numpy as np


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            info = [line.split(":", 1) for line in f if ":" in line]
    except OSError:
        return platform.processor() or "unknown"
    fields = {k.strip(): v.strip() for k, v in info}
    mhz = fields.get("cpu MHz")
    return f"{fields.get('model name', 'unknown')}" + (f" at {float(mhz) / 1000:.1f} GHz" if mhz else "")


def matmul_gflops(n: int = 1024, seconds: float = 0.5) -> float:
    """float32 GFLOP per CPU second of numpy's matrix product at n x n: the arithmetic ceiling
    an LSTM step approaches (run with OPENBLAS_NUM_THREADS=1, as the benchmarks set it)."""
    a = np.random.default_rng(0).standard_normal((n, n)).astype(np.float32)
    a @ a
    reps, t0 = 0, time.process_time()
    while time.process_time() - t0 < seconds:
        a @ a
        reps += 1
    return 2 * n ** 3 * reps / (time.process_time() - t0) / 1e9


def lstm_flops_per_hop(hidden_sizes, input_dim: int) -> int:
    """Multiply-adds x 2 of one hop through LSTMs of these sizes (input and recurrent products)."""
    return sum(2 * 4 * h * (h + input_dim) for h in hidden_sizes)


def describe() -> str:
    return (f"machine: {cpu_name()}, {os.cpu_count()} cores; float32 matrix product "
            f"{matmul_gflops():.0f} GFLOP per CPU second")


def cache_bytecode(checkout=None) -> str:
    """Write the bytecode of a checkout's packages (default: the ones imported here), as a
    user's first run or a non-editable install does, so a timed start-up does not include
    compiling their source; returns a note for the report.

    With PYTHONDONTWRITEBYTECODE set, as on this workplace's machines, Python would otherwise
    compile the project's modules at every start (40-60 ms of CPU; docs/performance.md).
    """
    import compileall
    import importlib.util
    from pathlib import Path
    packages = ("live2d_sync", "server")
    if checkout is not None:
        roots = [Path(checkout) / p for p in packages]
    else:
        # Where they are imported from; this checkout's own when they are not installed.
        specs = [importlib.util.find_spec(p) for p in packages]
        roots = [spec.submodule_search_locations[0] if spec else Path(__file__).resolve().parents[1] / p
                 for spec, p in zip(specs, packages)]
    for root in roots:
        compileall.compile_dir(str(root), quiet=1)
    set_ = "PYTHONDONTWRITEBYTECODE is set here; " if os.environ.get("PYTHONDONTWRITEBYTECODE") else ""
    return f"{set_}the project's bytecode is cached, as after any first run"
