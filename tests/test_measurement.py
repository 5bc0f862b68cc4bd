"""The benchmarks' one BLAS thread: the programs re-execute themselves with it."""

import os
import pathlib
import subprocess
import sys

from gpis_addon.measurement import THREAD_VARIABLES, blas_pinned

ROOT = pathlib.Path(__file__).resolve().parents[1]

SHOW = ("from gpis_addon.measurement import one_blas_thread; import os, sys; print('started', flush=True); "
        "one_blas_thread(); print(' '.join(os.environ.get(v, '-') for v in {names!r}), sys.argv[1:])")


def _unpinned_environment():
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARIABLES}
    env["OPENBLAS_NUM_THREADS"] = "2"
    return env


def test_blas_pinned_needs_every_variable_at_one():
    assert blas_pinned({name: "1" for name in THREAD_VARIABLES})
    assert not blas_pinned({})
    assert not blas_pinned({**{name: "1" for name in THREAD_VARIABLES}, "OPENBLAS_NUM_THREADS": "2"})


def test_one_blas_thread_re_executes_the_program_with_its_arguments():
    code = SHOW.format(names=THREAD_VARIABLES)
    done = subprocess.run([sys.executable, "-c", code, "a", "--b"], cwd=ROOT, env=_unpinned_environment(),
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    # The first run prints "started" and is replaced; the second prints it again and carries on.
    assert lines == ["started", "started", "1 1 1 ['a', '--b']"]


def test_the_benchmark_and_the_study_run_on_one_blas_thread():
    for module in ("gpis_addon.bench", "gpis_addon.study"):
        done = subprocess.run([sys.executable, "-m", module, "--help"], cwd=ROOT, env=_unpinned_environment(),
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
    source = (ROOT / "gpis_addon" / "bench.py").read_text() + (ROOT / "gpis_addon" / "study" / "__main__.py").read_text()
    assert source.count("one_blas_thread()") == 2
