"""Fuzz test of ``gpis.render_passes`` on random scenes built in bpy.

Each case builds a random scene: primitive meshes (closed, open, flat or
without faces) with random modifiers, transforms with mirrors and shears (a
rotated child of a non-uniformly scaled parent), random kernels and prior
settings within the panel's soft ranges, random render settings and a random
camera (perspective or orthographic, sometimes inside an object).  It renders
at 8 x 8 pixels, 1 sample, with a coarse SDF grid, in one process, and must
end either

- with a finished render whose passes are finite (no NaN or inf in any pass),
  Alpha in [0, 1] and Normal of length at most 1, or
- with a refusal: the operator's ERROR report (``RuntimeError("Error: ...")``)
  naming the setting or the object, and the file unchanged,

never with another exception or a traceback.  A case still running after
CASE_SECONDS is stopped by a timer signal and reported as a failure (a hang,
not a slow render: tiny renders take well under a second).

The same scenes feed ``gpis.sample_mesh`` (``test_fuzz_sample_mesh``, marked
slow): the first GPIS mesh is baked once at a random coarse resolution and
must end with new, valid mesh objects whose vertices are finite, or with a
refusal naming its cause and the file unchanged. Its default run bakes
DEFAULT_BAKE_CASES cases.

The default run is a fixed-seed sample of DEFAULT_CASES cases whose priors
keep the SDF band within a few object sizes; ``GPIS_FUZZ_CASES=200`` runs
that many cases over the panel's full soft ranges (``GPIS_FUZZ_SEED`` picks
the first seed).
"""

import math
import os
import re
import signal
import time

import bpy
import numpy as np
import pytest
from mathutils import Vector

DEFAULT_CASES = 16
DEFAULT_BAKE_CASES = 8
CASES = int(os.environ.get("GPIS_FUZZ_CASES", DEFAULT_CASES))
FIRST_SEED = int(os.environ.get("GPIS_FUZZ_SEED", 0))
WIDE = "GPIS_FUZZ_CASES" in os.environ
CASE_SECONDS = float(os.environ.get("GPIS_FUZZ_CASE_SECONDS", 120.0))

PASSES = ("Alpha", "Depth", "Normal", "Position", "Samples")
# A refusal names what is wrong: one of these owners starts the report.
REFUSAL = re.compile(r"^Error: (GPIS object '[^']+'|GPIS render settings|Camera '[^']+'|"
                     r"Scene '[^']+'|The active camera|The render needs about|The light|Light '|"
                     r"World)")
BAKE_REFUSAL = re.compile(r"^Error: (GPIS object '[^']+'|GPIS sample mesh|GPIS render settings|"
                          r"GPIS is not enabled|The active object|No active object)")
ID_COLLECTIONS = ("objects", "meshes", "images", "cameras", "lights", "materials", "volumes",
                  "textures", "node_groups", "worlds", "collections")


class CaseTimedOut(Exception):
    """Raised by the timer signal in a case that runs past CASE_SECONDS."""


def _log_uniform(rng, lo, hi):
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _add_primitive(rng, location):
    kind = rng.choice(["cube", "uv_sphere", "ico_sphere", "cylinder", "cone", "torus", "monkey",
                       "plane", "grid", "circle"],
                      p=[0.16, 0.14, 0.12, 0.1, 0.08, 0.12, 0.1, 0.06, 0.06, 0.06])
    size = float(rng.uniform(0.5, 1.5))
    ops = bpy.ops.mesh
    if kind == "cube":
        ops.primitive_cube_add(size=size, location=location)
    elif kind == "uv_sphere":
        ops.primitive_uv_sphere_add(radius=size, segments=int(rng.integers(6, 16)),
                                    ring_count=int(rng.integers(4, 9)), location=location)
    elif kind == "ico_sphere":
        ops.primitive_ico_sphere_add(radius=size, subdivisions=int(rng.integers(1, 3)),
                                     location=location)
    elif kind == "cylinder":
        ops.primitive_cylinder_add(radius=size, depth=size, vertices=int(rng.integers(5, 16)),
                                   end_fill_type=str(rng.choice(["NGON", "TRIFAN", "NOTHING"])),
                                   location=location)
    elif kind == "cone":
        ops.primitive_cone_add(radius1=size, radius2=float(rng.uniform(0.0, 0.5)), depth=size,
                               vertices=int(rng.integers(5, 16)), location=location)
    elif kind == "torus":
        ops.primitive_torus_add(major_radius=size, minor_radius=size * float(rng.uniform(0.1, 0.5)),
                                major_segments=int(rng.integers(6, 20)),
                                minor_segments=int(rng.integers(4, 10)), location=location)
    elif kind == "monkey":
        ops.primitive_monkey_add(size=size, location=location)
    elif kind == "plane":
        ops.primitive_plane_add(size=size, location=location)
    elif kind == "grid":
        ops.primitive_grid_add(x_subdivisions=4, y_subdivisions=4, size=size, location=location)
    else:
        ops.primitive_circle_add(radius=size, vertices=int(rng.integers(3, 12)),
                                 fill_type=str(rng.choice(["NGON", "NOTHING"])), location=location)
    obj = bpy.context.active_object
    obj.name = f"{kind.title()}{len(bpy.data.objects)}"
    return obj


def _add_modifiers(rng, obj):
    for _ in range(int(rng.integers(0, 3))):
        kind = str(rng.choice(["SUBSURF", "SOLIDIFY", "BEVEL", "ARRAY", "MIRROR", "DISPLACE",
                               "TRIANGULATE", "DECIMATE", "SIMPLE_DEFORM"]))
        modifier = obj.modifiers.new(kind.title(), kind)
        if kind == "SUBSURF":
            modifier.levels = 1
        elif kind == "SOLIDIFY":
            modifier.thickness = float(rng.uniform(-0.3, 0.3))
        elif kind == "BEVEL":
            modifier.width = float(rng.uniform(0.01, 0.2))
        elif kind == "ARRAY":
            modifier.count = 2
            modifier.relative_offset_displace = tuple(rng.uniform(-1.2, 1.2, 3))
        elif kind == "MIRROR":
            modifier.use_axis = tuple(bool(b) for b in rng.integers(0, 2, 3))
        elif kind == "DISPLACE":
            modifier.strength = float(rng.uniform(-0.3, 0.3))
        elif kind == "DECIMATE":
            modifier.ratio = float(rng.uniform(0.2, 1.0))
        elif kind == "SIMPLE_DEFORM":
            modifier.deform_method = str(rng.choice(["TWIST", "BEND", "TAPER", "STRETCH"]))
            modifier.angle = float(rng.uniform(-1.5, 1.5))
            modifier.factor = float(rng.uniform(-0.5, 0.5))


def _transform(rng, obj):
    obj.rotation_euler = tuple(rng.uniform(-math.pi, math.pi, 3))
    scale = rng.uniform(0.4, 1.6, 3) * np.where(rng.random(3) < 0.2, -1.0, 1.0)
    if WIDE and rng.random() < 0.1:
        scale *= _log_uniform(rng, 1e-3, 1e2)
    obj.scale = tuple(scale)
    if rng.random() < 0.3:  # a shear: rotated child of a non-uniformly scaled parent
        parent = bpy.data.objects.new(f"Parent{len(bpy.data.objects)}", None)
        bpy.context.scene.collection.objects.link(parent)
        parent.scale = tuple(rng.uniform(0.5, 1.5, 3) * np.where(rng.random(3) < 0.2, -1, 1))
        parent.rotation_euler = tuple(rng.uniform(-1.0, 1.0, 3))
        obj.parent = parent


def _prior(rng, settings):
    settings.enabled = True
    settings.kernel = str(rng.choice(["SQUARED_EXPONENTIAL", "MATERN32", "MATERN52",
                                      "RATIONAL_QUADRATIC"]))
    if WIDE:  # the panel's soft ranges
        settings.sigma = _log_uniform(rng, 1e-4, 1.0)
        settings.mean_scale = _log_uniform(rng, 0.01, 10.0)
        lengthscales = [_log_uniform(rng, 1e-3, 10.0) for _ in range(3)]
    else:     # SDF band 6 sigma / a below about 3 object sizes
        settings.sigma = _log_uniform(rng, 1e-4, 0.2)
        settings.mean_scale = _log_uniform(rng, 0.5, 10.0)
        lengthscales = [_log_uniform(rng, 0.03, 3.0) for _ in range(3)]
    settings.lengthscale = lengthscales[0]
    settings.anisotropic = bool(rng.random() < 0.3)
    settings.lengthscales = lengthscales
    settings.rq_alpha = _log_uniform(rng, 0.05, 20.0)
    settings.mean_offset = float(rng.uniform(-1.0, 1.0)) * settings.sigma * 3
    settings.surface = str(rng.choice(["DIFFUSE", "MIRROR", "MIX"]))
    settings.mirror_mix = float(rng.random())
    settings.color = tuple(rng.random(3))


def _camera(rng, targets):
    data = bpy.data.cameras.new("Camera")
    data.type = "ORTHO" if rng.random() < 0.25 else "PERSP"
    data.lens = float(rng.uniform(10.0, 100.0))
    data.ortho_scale = float(rng.uniform(1.0, 8.0))
    data.sensor_fit = str(rng.choice(["AUTO", "HORIZONTAL", "VERTICAL"]))
    data.shift_x, data.shift_y = (float(v) for v in rng.uniform(-0.3, 0.3, 2))
    data.clip_start = _log_uniform(rng, 0.01, 1.0)
    data.clip_end = float(rng.uniform(5.0, 100.0))
    camera = bpy.data.objects.new("Camera", data)
    bpy.context.scene.collection.objects.link(camera)
    target = Vector(targets[int(rng.integers(len(targets)))]) + Vector(rng.normal(0, 0.3, 3))
    direction = Vector(rng.normal(size=3)).normalized()
    distance = 0.2 if rng.random() < 0.1 else float(rng.uniform(3.0, 10.0))  # sometimes inside
    camera.location = target + distance * direction
    camera.rotation_euler = (target - camera.location).to_track_quat("-Z", "Y").to_euler()
    bpy.context.scene.camera = camera


def build_scene(seed):
    """A random scene in the current (empty) file; returns a description of it."""
    rng = np.random.default_rng(seed)
    scene = bpy.context.scene
    targets = []
    for _ in range(int(rng.integers(1, 3))):
        location = tuple(rng.uniform(-1.0, 1.0, 3))
        obj = _add_primitive(rng, location)
        _add_modifiers(rng, obj)
        _transform(rng, obj)
        if rng.random() < 0.9:
            _prior(rng, obj.gpis)
        targets.append(location)
    if rng.random() < 0.3:
        sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
        scene.collection.objects.link(sun)
        sun.rotation_euler = tuple(rng.uniform(-1.0, 1.0, 3))
    _camera(rng, targets)
    bpy.context.view_layer.update()

    render = scene.render
    render.resolution_x, render.resolution_y = 8, int(rng.choice([6, 8]))
    render.resolution_percentage = 100
    render.threads_mode, render.threads = "FIXED", 1
    settings = scene.gpis_render
    settings.method = str(rng.choice(["ADAPTIVE", "UNIFORM"]))
    settings.eta = _log_uniform(rng, 1e-8, 0.1)
    settings.n_steps = int(rng.integers(2, 65))
    settings.n_max = int(rng.choice([0, 0, 2, 8, 32]))
    settings.samples = 1
    settings.seed = int(rng.integers(0, 2**31 - 1))
    settings.sdf_resolution = int(rng.integers(24, 41))
    settings.max_bounces = int(rng.integers(0, 3))
    settings.memory_model = str(rng.choice(["NONE", "RENEWAL", "RENEWAL_PLUS", "GLOBAL"]))
    settings.output_path = ""
    for name in PASSES:
        setattr(settings, "pass_" + name.lower(), True)
    settings.pass_combined = bool(rng.random() < 0.3)
    settings.pass_combined_error = settings.pass_combined and bool(rng.random() < 0.5)
    return ", ".join(
        f"{o.name} {o.gpis.kernel if o.gpis.enabled else 'off'} sigma={o.gpis.sigma:.3g} "
        f"l={o.gpis.lengthscale:.3g} a={o.gpis.mean_scale:.3g} det="
        f"{np.linalg.det(np.array(o.matrix_world)[:3, :3]):.2f} "
        f"mods={[m.type for m in o.modifiers]}"
        for o in scene.objects if o.type == "MESH") + f", {settings.method}, " \
        f"camera {scene.camera.data.type}"


def _snapshot():
    return {name: sorted(item.name for item in getattr(bpy.data, name)) for name in ID_COLLECTIONS}


def _pixels(image):
    w, h = image.size
    values = np.empty(w * h * 4, dtype=np.float32)
    image.pixels.foreach_get(values)
    return values.reshape(h, w, 4)


def _on_alarm(signum, frame):
    raise CaseTimedOut(f"still running after {CASE_SECONDS:.0f} s")


def _run_case(operator, capfd, where, refusal):
    """Run ``operator()`` under the case's time bound. Returns ``(error, before)``:
    the refusal's message (None when it finished) and the file's snapshot from
    before the run. No traceback may be printed and the bound must hold; a
    refusal must match ``refusal``, name no failure and leave the file as it
    was, and anything else must finish."""
    before = _snapshot()
    capfd.readouterr()
    previous = signal.signal(signal.SIGALRM, _on_alarm)
    signal.setitimer(signal.ITIMER_REAL, CASE_SECONDS)
    try:
        outcome = operator()
        error = None
    except RuntimeError as exc:
        outcome, error = None, str(exc)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)
    output = capfd.readouterr()
    assert "Traceback" not in output.out + output.err, f"{where}: {output.out}{output.err}"
    assert "CaseTimedOut" not in (error or ""), f"{where}: {error}"
    if error is not None:
        assert refusal.match(error), f"{where}: not a refusal naming its cause: {error}"
        assert " failed: " not in error, f"{where}: {error}"
        assert _snapshot() == before, f"{where}: the refusal changed the file"
        return error.strip(), before
    assert outcome == {"FINISHED"}, f"{where}: {outcome}"
    return None, before


def run_case(seed, capfd):
    """Build and render case ``seed``: ("finished" | "refused", detail)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    description = build_scene(seed)
    settings = bpy.context.scene.gpis_render
    expected = [name for name, on in (("Alpha", True), ("Depth", True), ("Normal", True),
                                      ("Position", True), ("Samples", True),
                                      ("Combined", settings.pass_combined),
                                      ("CombinedError", settings.pass_combined_error)) if on]
    where = f"case {seed} ({description})"
    error, _ = _run_case(bpy.ops.gpis.render_passes, capfd, where, REFUSAL)
    if error is not None:
        return "refused", error
    for name in expected:
        pixels = _pixels(bpy.data.images["GPIS " + name])
        assert np.all(np.isfinite(pixels)), f"{where}: non-finite {name}"
        if name == "Alpha":
            assert np.all((pixels[..., 0] >= 0.0) & (pixels[..., 0] <= 1.0)), where
        if name == "Normal":
            assert np.all(np.linalg.norm(pixels[..., :3], axis=-1) <= 1.0 + 1e-5), where
    return "finished", description


def _run_cases(case, cases, label, capfd):
    """Run ``case(seed, capfd)`` for ``cases`` seeds from ``FIRST_SEED``, print a
    summary, and return the outcome counts and the failures (every case runs;
    all failures are listed at the end)."""
    start = time.perf_counter()
    outcomes = {"finished": 0, "refused": 0, "failed": 0}
    refusals = set()
    failures = []
    for seed in range(FIRST_SEED, FIRST_SEED + cases):
        try:
            kind, detail = case(seed, capfd)
        except AssertionError as exc:
            kind = "failed"
            failures.append(str(exc).splitlines()[0])
        outcomes[kind] += 1
        if kind == "refused":
            refusals.add(re.sub(r"'[^']*'", "'...'", detail))
    elapsed = time.perf_counter() - start
    with capfd.disabled():
        print(f"\n{label}: {cases} cases (seeds {FIRST_SEED}..{FIRST_SEED + cases - 1}: "
              f"{outcomes['finished']} finished, {outcomes['refused']} refused, "
              f"{outcomes['failed']} failed) in {elapsed:.1f} s")
        for refusal in sorted(refusals):
            print("  refused: " + refusal)
        for failure in failures:
            print("  FAILED: " + failure)
    return outcomes, failures


def test_fuzz_operator(extension, empty_file, capfd):
    outcomes, failures = _run_cases(run_case, CASES, "fuzz", capfd)
    assert not failures, failures
    # Both outcomes occur in the fixed sample, so it exercises both paths.
    assert outcomes["finished"] > 0 and outcomes["refused"] > 0


def bake_case(seed, capfd):
    """Build case ``seed`` and bake its first GPIS mesh: ("finished" | "refused", detail)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    description = build_scene(seed)
    rng = np.random.default_rng(seed + 10**6)
    sources = [o for o in bpy.context.scene.objects if o.type == "MESH" and o.gpis.enabled]
    if sources:
        bpy.context.view_layer.objects.active = sources[0]
    resolution = int(rng.integers(6, 25))
    where = f"bake {seed} (resolution {resolution}; {description})"
    error, before = _run_case(lambda: bpy.ops.gpis.sample_mesh(resolution=resolution, count=1, seed=seed),
                              capfd, where, BAKE_REFUSAL)
    if error is not None:
        return "refused", error
    baked = [o for o in bpy.data.objects if o.name not in before["objects"]]
    assert baked and all(o.type == "MESH" for o in baked), f"{where}: {baked}"
    for obj in baked:
        mesh = obj.data
        co = np.empty(3 * len(mesh.vertices))
        mesh.vertices.foreach_get("co", co)
        assert len(mesh.polygons) > 0 and np.all(np.isfinite(co)), where
        assert mesh.validate(verbose=False) is False, f"{where}: validate() found something to fix"
    return "finished", description


@pytest.mark.slow  # about 45 s: a rational quadratic kernel's torus grows to the memory limit
def test_fuzz_sample_mesh(extension, empty_file, capfd):
    outcomes, failures = _run_cases(bake_case, CASES if WIDE else DEFAULT_BAKE_CASES, "bake fuzz", capfd)
    assert not failures, failures
    assert outcomes["finished"] > 0 and outcomes["refused"] > 0
