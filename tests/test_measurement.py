"""The measuring programs' process settings: they re-execute themselves with them."""

import os
import pathlib
import subprocess
import sys

from gpis_addon.measurement import SETTINGS, settings_applied

ROOT = pathlib.Path(__file__).resolve().parents[1]

SHOW = ("from gpis_addon.measurement import measuring_process; import os, sys; print('started', flush=True); "
        "measuring_process(); print(' '.join(os.environ.get(v, '-') for v in {names!r}), sys.argv[1:])")


def _unset_environment():
    env = {k: v for k, v in os.environ.items() if k not in SETTINGS}
    env["OPENBLAS_NUM_THREADS"] = "2"
    return env


def test_settings_are_applied_only_when_every_variable_has_its_value():
    assert settings_applied(dict(SETTINGS))
    assert not settings_applied({})
    for name in SETTINGS:
        assert not settings_applied({**SETTINGS, name: "2"})


def test_the_program_is_re_executed_with_its_arguments_and_the_settings():
    names = tuple(SETTINGS)
    code = SHOW.format(names=names)
    done = subprocess.run([sys.executable, "-c", code, "a", "--b"], cwd=ROOT, env=_unset_environment(),
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    # The first run prints "started" and is replaced; the second prints it again and carries on.
    assert lines == ["started", "started", f"{' '.join(SETTINGS[n] for n in names)} ['a', '--b']"]


def test_the_benchmark_and_the_study_measure_with_the_settings():
    for module in ("gpis_addon.bench", "gpis_addon.study"):
        done = subprocess.run([sys.executable, "-m", module, "--help"], cwd=ROOT, env=_unset_environment(),
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
    source = (ROOT / "gpis_addon" / "bench.py").read_text() + (ROOT / "gpis_addon" / "study" / "__main__.py").read_text()
    assert source.count("measuring_process()") == 2
