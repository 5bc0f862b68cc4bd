"""The core never imports bpy."""

import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_core_imports_with_bpy_blocked():
    core = ROOT / "gpis_addon"
    modules = sorted(".".join(p.relative_to(core).with_suffix("").parts)
                     for p in core.rglob("*.py") if p.name not in ("__init__.py", "__main__.py"))
    code = ("import sys; sys.modules['bpy'] = None; sys.modules['mathutils'] = None; import gpis_addon; "
            + "; ".join(f"import gpis_addon.{m}" for m in modules) + "; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
