"""One BLAS thread for the command-line benchmarks and studies.

After each call OpenBLAS's helper threads spin for a while, waiting for the
next one. A process that makes a small BLAS call on every marching step
(``PlaneSDF.value``'s ``(R, 3) @ (3,)``, the uniform marcher's factorizations)
therefore keeps a second core busy without running faster: on an idle
2-core machine its CPU time doubles while its wall time stays the same (the
long-chord benchmark: 2.1 s CPU for 1.1 s wall, 1.05 s of each with one
thread; uniform N = 32 per 10 lengthscales: 1.37 s CPU for 0.71 s wall,
0.67 s of each). A CPU-time figure of such a process measures the spinning,
not the method, and how much of it depends on what else the machine runs.
The benchmarks and the study's command line therefore run on one BLAS
thread: ``one_blas_thread()`` re-executes the program with the thread
variables set to 1 before numpy starts its threads.
"""

import os
import sys

THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def blas_pinned(environ=None):
    """Whether every BLAS thread variable of ``environ`` (default ``os.environ``) is 1."""
    environ = os.environ if environ is None else environ
    return all(environ.get(name) == "1" for name in THREAD_VARIABLES)


def one_blas_thread():
    """Re-execute this program (``sys.orig_argv``) with one BLAS thread, unless it has one.

    For a program's ``__main__`` only: the process is replaced.
    """
    if blas_pinned():
        return
    env = dict(os.environ, **{name: "1" for name in THREAD_VARIABLES})
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
