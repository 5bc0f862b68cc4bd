"""Build the extension packages (one zip per platform) into ``dist/``.

1. Downloads, for each platform in the manifest, the wheels its ``wheels``
   list names (package and version are read from the file names; numpy is
   never bundled, Blender ships it) into ``wheels/``::

       pip download NAME==VERSION --no-deps --only-binary=:all:
           --python-version=3.11 --platform=<tag> -d wheels

2. Checks that the manifest lists exactly the downloaded files, one wheel per
   package for each platform, and prints the list to paste when it does not.
3. Runs Blender's own ``extension validate`` and ``extension build
   --split-platforms``.

Run from anywhere with the virtual environment's Python::

    .venv/bin/python scripts/build_extension.py [--skip-download]
"""

import argparse
import os
import shutil
import subprocess
import sys
import tomllib

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO_ROOT)

from operators import source_extension  # noqa: E402

MANIFEST = os.path.join(REPO_ROOT, "blender_manifest.toml")
WHEELS_DIR = os.path.join(REPO_ROOT, "wheels")
DIST_DIR = os.path.join(REPO_ROOT, "dist")
PYTHON_VERSION = "3.11"

# pip platform tag asked for, per Blender platform: the oldest system each
# Blender 4.2-5.0 build runs on (glibc 2.28, macOS 11).  scipy has no Apple
# Silicon wheel for macOS 11, so that platform needs macOS 12.
PIP_PLATFORMS = {
    "linux-x64": "manylinux_2_28_x86_64",
    "windows-x64": "win_amd64",
    "windows-arm64": "win_arm64",
    "macos-x64": "macosx_11_0_x86_64",
    "macos-arm64": "macosx_12_0_arm64",
}


# Substrings of a wheel's platform tag that make it run on a Blender platform.
WHEEL_PLATFORM_MARKERS = {
    "linux-x64": ("linux", "x86_64"),
    "windows-x64": ("win_amd64",),
    "windows-arm64": ("win_arm64",),
    "macos-x64": ("macosx", "x86_64"),
    "macos-arm64": ("macosx", "arm64"),
}


def read_manifest():
    with open(MANIFEST, "rb") as f:
        return tomllib.load(f)


def wheel_requirement(filename):
    """``scipy-1.17.1-cp311-...whl`` -> ``("scipy", "1.17.1")``."""
    name, version = os.path.basename(filename).split("-")[:2]
    return name.lower().replace("_", "-"), version


def download(requirements, platforms):
    """Download each requirement for each platform; returns {platform: [filenames]}."""
    os.makedirs(WHEELS_DIR, exist_ok=True)
    found = {}
    for platform in platforms:
        tag = PIP_PLATFORMS[platform]
        before = set(os.listdir(WHEELS_DIR))
        for name, version in requirements:
            subprocess.run(
                [sys.executable, "-m", "pip", "download", f"{name}=={version}", "--no-deps",
                 "--only-binary=:all:", f"--python-version={PYTHON_VERSION}",
                 f"--platform={tag}", "-d", WHEELS_DIR, "-q", "--disable-pip-version-check"],
                check=True,
            )
        found[platform] = sorted(set(os.listdir(WHEELS_DIR)) - before)
    return found


def wheel_runs_on(filename, platform):
    """Whether a wheel's platform tag (its last dash field) suits a Blender platform."""
    tag = os.path.basename(filename)[:-len(".whl")].split("-")[-1]
    return tag == "any" or all(marker in tag for marker in WHEEL_PLATFORM_MARKERS[platform])


def check_manifest(manifest, requirements):
    """Compare the manifest's wheel list with wheels/; returns (problems, files present)."""
    listed = sorted(os.path.basename(w) for w in manifest.get("wheels", []))
    problems = []
    for platform in manifest["platforms"]:
        for name, version in requirements:
            matching = [f for f in listed
                        if wheel_requirement(f) == (name, version) and wheel_runs_on(f, platform)]
            if len(matching) != 1:
                problems.append(f"{platform} needs exactly one {name} {version} wheel, "
                                f"the manifest lists {len(matching)}")
    for w in manifest.get("wheels", []):
        if not w.startswith("./wheels/"):
            problems.append(f"wheel path {w!r} is not under ./wheels/")
    present = sorted(f for f in os.listdir(WHEELS_DIR) if f.endswith(".whl")
                     and wheel_requirement(f) in requirements)
    for f in sorted(set(listed) - set(present)):
        problems.append(f"listed but not in wheels/: {f}")
    for f in sorted(set(present) - set(listed)):
        problems.append(f"in wheels/ but not listed: {f}")
    if any(wheel_requirement(f)[0] == "numpy" for f in listed):
        problems.append("numpy must not be bundled: Blender ships it")
    return problems, present


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-download", action="store_true",
                        help="use the wheels already in wheels/")
    args = parser.parse_args(argv)

    manifest = read_manifest()
    requirements = sorted({wheel_requirement(w) for w in manifest.get("wheels", [])})
    platforms = manifest["platforms"]
    unknown = [p for p in platforms if p not in PIP_PLATFORMS]
    if unknown:
        sys.exit(f"error: no pip platform tag known for {unknown}")

    if not args.skip_download:
        found = download(requirements, platforms)
        for platform, files in found.items():
            print(f"{platform}: {', '.join(files) or 'already present'}")
    elif not os.path.isdir(WHEELS_DIR):
        sys.exit(f"error: {WHEELS_DIR} does not exist: run without --skip-download to fetch the wheels")

    problems, present = check_manifest(manifest, requirements)
    if problems:
        print("error: the manifest's wheel list does not match wheels/:", file=sys.stderr)
        for p in problems:
            print("  " + p, file=sys.stderr)
        print("expected:\nwheels = [\n" + "".join(f'  "./wheels/{f}",\n' for f in present) + "]",
              file=sys.stderr)
        return 1

    user_resources = source_extension.use_private_user_resources()
    try:
        if source_extension.extension_cli(["validate", REPO_ROOT]) != 0:
            return 1
        os.makedirs(DIST_DIR, exist_ok=True)
        return source_extension.extension_cli(
            ["build", "--source-dir", REPO_ROOT, "--output-dir", DIST_DIR, "--split-platforms"])
    finally:
        shutil.rmtree(user_resources, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
