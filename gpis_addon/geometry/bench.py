"""Speed and accuracy of the mesh signed distance grid: ``python -m gpis_addon.geometry.bench``.

Run from a checkout: the meshes are the procedural test meshes of
``tests/meshes.py`` (UV spheres, tori, an open bent tube). Printed per mesh:
triangles, grid shape, sign rule, build wall and CPU time, evaluation cost
on 1e6 uniform random points of the grid box (the cache-unfriendly case),
Lipschitz constant, and ``measure_error(20000)`` absolute and in grid
spacings.

``--bands 0.3,1,3,6e6`` instead times the build of one test mesh
(``--mesh torus`` or ``notched_cube``) for each truncation band ``B``, the
case that grows with a large sigma (``B = 6 sigma / a`` for a mean
``a * sdf``); ``--mesh-file`` takes an ``.npz`` with arrays ``v`` and ``t``.
"""

import argparse
import pathlib
import sys
import time

import numpy as np

from .mesh_sdf import MeshSDF


def _test_meshes():
    tests = pathlib.Path(__file__).resolve().parents[2] / "tests"
    if not (tests / "meshes.py").is_file():
        raise SystemExit(f"the SDF benchmark needs the test meshes of a checkout ({tests / 'meshes.py'})")
    sys.path.insert(0, str(tests))
    import meshes
    return meshes


def benchmark():
    """Print build time, evaluation cost, Lipschitz constant and error per mesh."""
    m = _test_meshes()
    cases = [
        ("UV sphere", m.uv_sphere(1.0, 100, 51)),
        ("UV sphere", m.uv_sphere(1.0, 316, 159)),
        ("torus", m.torus(1.0, 0.35, 100, 50)),
        ("torus", m.torus(1.0, 0.35, 316, 158)),
        ("open bent tube", m.torus(1.0, 0.35, 100, 50, u_span=1.5 * np.pi)),
    ]
    rng = np.random.default_rng(1)
    print(f"{'mesh':<16}{'triangles':>10}{'grid':>14}{'sign':>13}{'build s':>9}{'cpu s':>7}"
          f"{'ns/point':>10}{'Lipschitz':>11}{'max err':>10}{'err/h':>7}")
    for name, (v, t) in cases:
        cpu = time.process_time()
        sdf = MeshSDF(v, t)
        cpu = time.process_time() - cpu
        x = rng.uniform(sdf.box[0], sdf.box[1], size=(1_000_000, 3))
        sdf.value(x[:1000])
        started = time.perf_counter()
        sdf.value(x)
        ns = (time.perf_counter() - started) * 1e9 / len(x)
        err = sdf.measure_error(20000, seed=0)
        grid = "x".join(str(n) for n in sdf.shape)
        print(f"{name:<16}{len(sdf.triangles):>10}{grid:>14}{sdf.sign_rule:>13}{sdf.build_seconds:>9.2f}"
              f"{cpu:>7.2f}{ns:>10.0f}{sdf.lipschitz:>11.4f}{err:>10.2e}{err / sdf.spacing:>7.3f}")


def band_benchmark(bands, mesh="torus", mesh_file=None, resolution=128):
    """Print build CPU and wall time of one mesh for each band in ``bands``."""
    if mesh_file is not None:
        data = np.load(mesh_file)
        v, t = data["v"], data["t"]
    else:
        m = _test_meshes()
        v, t = m.torus(1.0, 0.35, 100, 50) if mesh == "torus" else m.notched_cube(2.0, 8)
    print(f"{'band':>10}{'grid':>14}{'h':>9}{'exact band':>12}{'cpu s':>8}{'wall s':>8}")
    for band in bands:
        cpu = time.process_time()
        sdf = MeshSDF(v, t, resolution=resolution, band=band)
        cpu = time.process_time() - cpu
        grid = "x".join(str(n) for n in sdf.shape)
        print(f"{band:>10.3g}{grid:>14}{sdf.spacing:>9.4f}{sdf.exact_band:>12.4f}{cpu:>8.2f}"
              f"{sdf.build_seconds:>8.2f}", flush=True)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bands", type=lambda text: [float(b) for b in text.split(",")])
    parser.add_argument("--mesh", choices=("torus", "notched_cube"), default="torus")
    parser.add_argument("--mesh-file")
    parser.add_argument("--resolution", type=int, default=128)
    args = parser.parse_args(argv)
    if args.bands:
        band_benchmark(args.bands, args.mesh, args.mesh_file, args.resolution)
    else:
        benchmark()


if __name__ == "__main__":
    main()
