"""Process settings of the programs that measure (the benchmarks, the study).

**One BLAS thread.** After each call OpenBLAS's helper threads spin for a
while, waiting for the next one. A process that makes a small BLAS call on
every marching step (``PlaneSDF.value``'s ``(R, 3) @ (3,)``, the uniform
marcher's factorizations) therefore keeps a second core busy without running
faster: on an idle 2-core machine its CPU time doubles while its wall time
stays the same (the long-chord benchmark: 2.1 s CPU for 1.1 s wall, 1.05 s
of each with one thread; uniform N = 32 per 10 lengthscales: 1.37 s CPU for
0.71 s wall, 0.67 s of each). A CPU-time figure of such a process measures
the spinning, not the method, and how much of it depends on what else the
machine runs.

**Freed memory kept (glibc).** glibc's allocator maps large blocks afresh
from the kernel, which zeroes every page on first touch, and returns freed
memory at the top of the heap; where "large" begins moves with what the
process freed before (its dynamic mmap threshold). A march that allocates
many temporaries of a few MiB (the uniform marcher's covariance batches)
then takes a time that depends on what ran before it in the same process:
uniform N = 32 on the canonical sphere took 1.1 s or 2.0 s, 6 s of it system
time (7 million page faults for nine marches). ``MALLOC_MMAP_THRESHOLD_``
(at glibc's largest value, 32 MiB) and ``MALLOC_TRIM_THRESHOLD_`` (2 GiB)
fix both limits, so freed blocks are reused: 1.1 s every time, 24,000
faults; either one alone does not do it. The adaptive marcher's times move
by less than the machine's noise. Other allocators ignore the variables.

``measuring_process()`` re-executes the program with these variables set
(``SETTINGS``) before numpy starts its threads or allocates.
"""

import os
import sys

THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
ALLOCATOR_VARIABLES = {"MALLOC_MMAP_THRESHOLD_": str(2**25), "MALLOC_TRIM_THRESHOLD_": str(2**31)}
SETTINGS = {**{name: "1" for name in THREAD_VARIABLES}, **ALLOCATOR_VARIABLES}


def settings_applied(environ=None):
    """Whether ``environ`` (default ``os.environ``) holds every value of ``SETTINGS``."""
    environ = os.environ if environ is None else environ
    return all(environ.get(name) == value for name, value in SETTINGS.items())


def measuring_process():
    """Re-execute this program (``sys.orig_argv``) with ``SETTINGS``, unless it has them.

    For a program's ``__main__`` only: the process is replaced.
    """
    if settings_applied():
        return
    env = dict(os.environ, **SETTINGS)
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
