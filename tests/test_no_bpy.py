"""The core never imports bpy, and the extension zip holds only what Blender runs."""

import pathlib
import subprocess
import sys
import tomllib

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


def test_the_zip_leaves_out_every_top_level_entry_blender_does_not_run():
    """Each tracked top-level entry is either part of the running extension or
    excluded from the zip by the manifest (documents, tests, tools)."""
    manifest = tomllib.loads((pathlib.Path(ROOT) / "blender_manifest.toml").read_text())
    excluded = set(manifest["build"]["paths_exclude_pattern"])
    tracked = subprocess.run(["git", "ls-tree", "--name-only", "HEAD"], cwd=ROOT, capture_output=True,
                             text=True, check=True).stdout.split()
    assert "gpis_addon" in tracked
    shipped = {"__init__.py", "blender_manifest.toml", "gpis_addon", "operators", "README.md"}
    for name in tracked:
        if name in shipped:
            continue
        assert f"/{name}/" in excluded or f"/{name}" in excluded, f"{name} would be shipped in the zip"
