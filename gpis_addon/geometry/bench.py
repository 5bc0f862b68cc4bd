"""Speed and accuracy of the mesh signed distance grid: ``python -m gpis_addon.geometry.bench``.

Run from a checkout: the meshes are the procedural test meshes of
``tests/meshes.py`` (UV spheres, tori, an open bent tube). Printed per mesh:
triangles, grid shape, sign rule, build wall and CPU time, evaluation cost
on 1e6 uniform random points of the grid box (the cache-unfriendly case),
Lipschitz constant, and ``measure_error(20000)`` absolute and in grid
spacings.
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


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.parse_args(argv)
    benchmark()


if __name__ == "__main__":
    main()
