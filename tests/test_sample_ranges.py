"""Sample ranges: parts of a render merge into the single run bit for bit.

The samples are summed over the canonical dyadic tree of
``gpis_addon.render.parts``; whatever the split of ``[0, S)`` into ranges,
the merged float64 sums (and so the passes) are the single run's.
"""

import numpy as np
import pytest

from gpis_addon.field import GPIS
from gpis_addon.geometry.means import SphereSDF
from gpis_addon.gp.kernels import SquaredExponential
from gpis_addon.render import parts
from gpis_addon.render.camera import Camera
from gpis_addon.render.integrator import Shading
from gpis_addon.render.lights import SunLight
from gpis_addon.render.materials import Material
from gpis_addon.render.passes import RAYS_PER_TILE, render_passes

PLAIN = ("Alpha", "Depth", "Normal", "Position", "Samples")
SHADED = ("Alpha", "Combined", "CombinedError")
SAMPLES = 256


def camera(width=8, height=6):
    m = np.eye(4)
    m[2, 3] = 5.0
    return Camera(matrix_world=m, resolution_x=width, resolution_y=height, lens=50.0,
                  sensor_width=36.0, clip_start=0.1, clip_end=100.0)


def sphere(radius=1.0, sigma=0.05):
    return [GPIS(SphereSDF((0.1, 0.05, 0.0), radius), SquaredExponential(sigma, 0.3))]


def shading():
    return Shading(materials=[Material((0.8, 0.5, 0.2))],
                   lights=[SunLight(np.array([0.48, 0.29, 0.83]) / np.linalg.norm(
                       [0.48, 0.29, 0.83]), 2.5)],
                   world=(0.1, 0.1, 0.1), max_bounces=1)


def render(sample_range=None, samples=SAMPLES, fields=None, **kw):
    return render_passes(fields or sphere(), camera(), samples=samples, passes=PLAIN, seed=5,
                         sample_range=sample_range, **kw)


@pytest.fixture(scope="module")
def full():
    return render()


def assert_same_passes(a, b):
    assert a.keys() == b.keys()
    for name in a:
        assert a[name].dtype == b[name].dtype
        assert np.array_equal(a[name], b[name]), name


def assert_same_sums(film, other):
    assert np.array_equal(film.hits, other.hits)
    assert film.sums.keys() == other.sums.keys()
    for n in film.sums:
        assert np.array_equal(film.sums[n], other.sums[n]), n


def merged_files(tmp_path, results):
    paths = []
    for k, result in enumerate(results):
        path = tmp_path / f"part{k}.exr"
        parts.write_part(path, result.passes, result.sums, {"gpis/method": "adaptive"})
        paths.append(path)
    return parts.merge_parts(paths)


# --- the dyadic tree ---------------------------------------------------------------

@pytest.mark.parametrize("start, stop", [(0, 1), (0, 256), (0, 100), (100, 256), (3, 17),
                                         (64, 128), (1, 1023)])
def test_canonical_blocks_are_the_stack_of_a_sample_by_sample_push(start, stop):
    blocks = parts.canonical_blocks(start, stop)
    lo = start
    for b_lo, size in blocks:
        assert b_lo == lo and size & (size - 1) == 0 and b_lo % size == 0
        # maximal: the parent block is not inside the range
        parent = b_lo - b_lo % (2 * size)
        assert parent < start or parent + 2 * size > stop
        lo += size
    assert lo == stop
    stack = parts.BlockStack()
    deepest = 0
    for s in range(start, stop):
        stack.push(s, parts.Film(1, ["Alpha"]))
        deepest = max(deepest, len(stack.blocks))
    assert [b for b, _ in stack.blocks] == blocks
    assert deepest == parts.max_blocks(start, stop) <= 2 * (stop - start).bit_length()
    if start == 0:
        assert deepest <= stop.bit_length()


def test_block_sums_follow_the_tree_not_the_order():
    """The sum over [0, 4) of values x_k is (x0 + x1) + (x2 + x3), whatever the split."""
    x = np.array([1.0, 1e-16, 1e-16, 1e-16])
    stack = parts.BlockStack()
    for s, v in enumerate(x):
        film = parts.Film(1, ["Alpha"])
        film.hits[:] = v
        stack.push(s, film)
    tree = (x[0] + x[1]) + (x[2] + x[3])
    sequential = ((x[0] + x[1]) + x[2]) + x[3]
    assert tree != sequential  # the test can tell the two orders apart
    assert stack.blocks[0][1].hits[0] == tree
    left, right = parts.BlockStack(), parts.BlockStack()
    for s, v in enumerate(x):
        film = parts.Film(1, ["Alpha"])
        film.hits[:] = v
        (left if s < 1 else right).push(s, film)
    merged = parts.merge_blocks(left.blocks + right.blocks)
    assert [b for b, _ in merged] == [(0, 4)] and merged[0][1].hits[0] == tree


# --- renders -------------------------------------------------------------------------

def test_full_render_is_one_block_with_the_passes_of_its_sums(full):
    assert [b for b, _ in full.sums.blocks] == [(0, SAMPLES)]
    assert full.sums.sample_range == (0, SAMPLES) and full.sums.identity == {}
    film = parts.fold(full.sums.blocks, 48, PLAIN)
    assert_same_passes(film.passes(SAMPLES, 6, 8), full.passes)


@pytest.mark.parametrize("split", [((0, 64), (64, 128), (128, 256)),
                                   ((0, 100), (100, 256)),
                                   ((200, 256), (3, 200), (0, 3))])
def test_parts_merge_into_the_single_run_bit_for_bit(full, tmp_path, split):
    results = [render(r) for r in split]
    for r, result in zip(split, results):
        assert result.samples_done == r[1] - r[0] and result.sums.sample_range == r
        assert [b for b, _ in result.sums.blocks] == parts.canonical_blocks(*r)
    merged = parts.merge_blocks([b for res in results for b in res.sums.blocks])
    assert [b for b, _ in merged] == [(0, SAMPLES)]
    assert_same_sums(merged[0][1], full.sums.blocks[0][1])
    passes, attributes = merged_files(tmp_path, results)
    assert_same_passes(passes, full.passes)
    assert attributes["gpis/samples"] == SAMPLES and attributes["gpis/seed"] == 5
    assert attributes["gpis/method"] == "adaptive" and "gpis/blocks" not in attributes


def test_a_part_file_keeps_its_sums_bit_for_bit(tmp_path):
    result = render((0, 100))
    path = tmp_path / "part.exr"
    parts.write_part(path, result.passes, result.sums)
    attributes, part = parts.read_part(path)
    assert attributes["gpis/sample_range"] == "0:100" and attributes["gpis/samples"] == 100
    assert [b for b, _ in part.blocks] == [(0, 64), (64, 32), (96, 4)]
    for (_, film), (_, original) in zip(part.blocks, result.sums.blocks):
        assert_same_sums(film, original)
    from gpis_addon.render.exr import read_multilayer_exr
    shown = read_multilayer_exr(path, layer="ViewLayer")
    assert_same_passes(shown, result.passes)


def test_combined_and_its_error_merge_exactly(tmp_path):
    kw = dict(samples=16, passes=SHADED, seed=2, shading=shading())
    single = render_passes(sphere(), camera(), **kw)
    results = [render_passes(sphere(), camera(), sample_range=r, **kw)
               for r in ((0, 5), (5, 16))]
    paths = []
    for k, result in enumerate(results):
        paths.append(tmp_path / f"p{k}.exr")
        parts.write_part(paths[-1], result.passes, result.sums)
    passes, _ = parts.merge_parts(paths)
    assert_same_passes(passes, single.passes)
    assert np.count_nonzero(passes["CombinedError"]) > 0


def test_stopping_after_k_samples_is_exactly_the_k_sample_render(full):
    per_batch = RAYS_PER_TILE // 48   # samples of an 8 x 6 image per batch

    def stop(fraction):
        return False

    stopped = render(max_rays_per_batch=RAYS_PER_TILE, progress=stop)
    assert stopped.cancelled and stopped.samples_done == per_batch
    assert stopped.sums.sample_range == (0, per_batch)
    assert_same_passes(stopped.passes, render(samples=per_batch).passes)
    part = render((50, SAMPLES), max_rays_per_batch=RAYS_PER_TILE, progress=stop)
    assert part.samples_done == per_batch
    assert_same_passes(part.passes, render((50, 50 + per_batch)).passes)


# --- refusals --------------------------------------------------------------------

@pytest.fixture(scope="module")
def part_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("parts")

    def write(name, sample_range, samples=32, fields=None, **kw):
        result = render(sample_range, samples=samples, fields=fields, **kw)
        path = folder / f"{name}.exr"
        parts.write_part(path, result.passes, result.sums)
        return path

    return {"a": write("a", (0, 16)), "b": write("b", (16, 32)),
            "b_scene": write("b_scene", (16, 32), fields=sphere(radius=0.9)),
            "b_eta": write("b_eta", (16, 32), eta=2e-3),
            "b_total": write("b_total", (16, 32), samples=48),
            "overlap": write("overlap", (8, 32)),
            "late": write("late", (20, 32)),
            "full": write("full", (0, 32))}


def test_merge_of_matching_parts_works(part_files):
    passes, attributes = parts.merge_parts([part_files["b"], part_files["a"]])
    assert attributes["gpis/samples"] == 32
    single, _ = parts.merge_parts([part_files["full"]])
    assert_same_passes(passes, single)


@pytest.mark.parametrize("other, message", [
    ("b_scene", "different scenes"), ("b_eta", "different settings"),
    ("b_total", "different total samples"), ("overlap", "overlap"),
    ("late", "samples 16 to 19 are in no part")])
def test_merge_refuses_parts_that_do_not_make_one_frame(part_files, other, message):
    with pytest.raises(parts.PartError, match=message):
        parts.merge_parts([part_files["a"], part_files[other]])


def test_merge_refuses_other_seeds_and_missing_ends(part_files, tmp_path):
    result = render_passes(sphere(), camera(), samples=32, passes=PLAIN, seed=6,
                           sample_range=(16, 32))
    path = tmp_path / "seed6.exr"
    parts.write_part(path, result.passes, result.sums)
    with pytest.raises(parts.PartError, match="different seeds"):
        parts.merge_parts([part_files["a"], path])
    with pytest.raises(parts.PartError, match="samples 16 to 31 of the 32 are in no part"):
        parts.merge_parts([part_files["a"]])
    with pytest.raises(parts.PartError, match="samples 0 to 15 of the 32"):
        parts.merge_parts([part_files["b"]])


def test_merge_refuses_files_that_are_not_parts(tmp_path, full):
    from gpis_addon.render.exr import write_multilayer_exr
    path = tmp_path / "frame.exr"
    write_multilayer_exr(path, full.passes)
    with pytest.raises(parts.PartError, match="not a GPIS render part"):
        parts.merge_parts([path])
    with pytest.raises(parts.PartError, match="no part files"):
        parts.merge_parts([])


def test_merge_refuses_files_that_are_not_openexr_or_are_cut_short(part_files, tmp_path):
    junk = tmp_path / "junk.exr"
    junk.write_text("junk\n")
    cut = tmp_path / "cut.exr"
    data = part_files["b"].read_bytes()
    for size in (300, len(data) // 2):
        cut.write_bytes(data[:size])
        for path in (junk, cut):
            with pytest.raises(parts.PartError, match=f"{path}: not an OpenEXR file, or a damaged one"):
                parts.merge_parts([part_files["a"], path])


@pytest.mark.parametrize("bad", [(0, 0), (-1, 4), (3, 2), (0, 33), (0.5, 4), (1, 2, 3), 7])
def test_sample_range_is_checked(bad):
    with pytest.raises(ValueError, match="sample_range"):
        render_passes(sphere(), camera(), samples=32, sample_range=bad)


def test_memory_estimate_counts_the_blocks_kept():
    from gpis_addon.render.film import summed_values_per_pixel
    from gpis_addon.render.passes import estimated_memory
    # One sample of 256 x 256 pixels fills a piece, so only the blocks differ.
    image = camera(256, 256)
    per_film = 256 * 256 * 8 * summed_values_per_pixel(PLAIN)
    one = estimated_memory(image, PLAIN, samples=1)
    assert parts.max_blocks(0, 1) == 1 and parts.max_blocks(0, 256) == 8
    assert estimated_memory(image, PLAIN, samples=256) - one == 7 * per_film
    assert parts.max_blocks(1, 255) > 8
    assert estimated_memory(image, PLAIN, samples=(1, 255)) - one == \
        (parts.max_blocks(1, 255) - 1) * per_film


def _traced_peak(*args, **kwargs):
    """Peak bytes numpy allocates during ``march(*args, **kwargs)`` (tracemalloc)."""
    import tracemalloc

    from gpis_addon.marching.march import march
    tracemalloc.start()
    try:
        march(*args, **kwargs)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_memory_estimate_counts_the_uniform_covariances():
    """With the uniform method the estimate counts, instead of the adaptive
    working set, one batch of ``(N + 1, N + 1)`` covariances per piece, which
    bounds what a uniform march allocates (traced peak, within 25%); with a
    shaded pass, the online sampler's blocks of secondary rays whose memory
    holds up to ``MAX_OBSERVATIONS`` values, which bound their traced peak
    too. A render with an absurd N is refused before it starts, naming N."""
    from gpis_addon.marching.march import march, uniform_batch_bytes
    from gpis_addon.marching.memory import MAX_OBSERVATIONS, secondary_memory
    from gpis_addon.render.passes import estimated_memory
    image = camera(256, 256)
    for names, observations in ((PLAIN, 0), (SHADED, MAX_OBSERVATIONS)):
        def grown(n_steps):
            return estimated_memory(image, names, workers=2, samples=4, n_steps=n_steps)
        assert grown(400) - grown(32) == 2 * (uniform_batch_bytes(400, observations=observations)
                                              - uniform_batch_bytes(32, observations=observations))
    field = sphere()[0]
    rng = np.random.default_rng(0)
    rays = 2048
    origins = np.column_stack([rng.uniform(-0.6, 0.6, rays), np.full(rays, -3.0),
                               rng.uniform(-0.6, 0.6, rays)])
    directions = np.tile([0.0, 1.0, 0.0], (rays, 1))
    for n_steps in (200, 400):
        peak = _traced_peak(field, origins[:64], directions[:64], 0.0, 6.0, seed=1, method="uniform",
                            n_steps=n_steps)
        assert peak <= uniform_batch_bytes(n_steps, 64) <= 1.25 * peak
    for n_steps in (8, 16, 32):
        first = march(field, origins, directions, 0.0, 6.0, seed=1, method="uniform", n_steps=n_steps,
                      keep_memory=True)
        hit = np.flatnonzero(np.isfinite(first.t))
        turned = first.normal[hit] + 0.3 * rng.normal(size=(hit.size, 3))
        turned /= np.linalg.norm(turned, axis=1, keepdims=True)
        memory = secondary_memory(first, hit, turned, "global")
        assert memory.size == MAX_OBSERVATIONS
        peak = _traced_peak(field, first.position[hit], turned, 1e-4, 6.0, seed=2, method="uniform",
                            n_steps=n_steps, memory=memory)
        assert peak <= uniform_batch_bytes(n_steps, hit.size, MAX_OBSERVATIONS) <= 4 * peak
    with pytest.raises(ValueError, match="with uniform N = 100000 needs about .* lower the resolution percentage, N,"):
        render_passes(sphere(), camera(), samples=1, method="uniform", n_steps=100000)


@pytest.mark.parametrize("names", [PLAIN, SHADED], ids=["plain", "shaded"])
def test_memory_estimate_counts_only_the_pieces_a_render_has(names):
    """A piece holds at most the render's rays, and no more pieces are in flight
    than the render has (sample, tile) units: a small image on many processes
    needs what it needs on one, while a large one needs a piece per process
    (shaded pieces shrink as processes are added, ``shaded_rays_per_batch``)."""
    from gpis_addon.render.passes import RAYS_PER_TILE, estimated_memory
    small, large = camera(32, 32), camera(1024, 1024)
    assert estimated_memory(small, names, workers=64) == estimated_memory(small, names, workers=1)
    one_piece = estimated_memory(large, names, workers=2) - estimated_memory(large, names, workers=1)
    if names == PLAIN:
        assert one_piece > 0
        assert estimated_memory(large, names, workers=8) - estimated_memory(large, names, workers=1) == 7 * one_piece
    # Two samples of one tile: two units, so two processes hold a piece each, not three.
    tile = camera(RAYS_PER_TILE // 64, 64) if names == PLAIN else camera(32, 32)
    two = estimated_memory(tile, names, workers=2, samples=2)
    assert estimated_memory(tile, names, workers=3, samples=2) == two > estimated_memory(tile, names, workers=1, samples=2)


def test_scene_fingerprint_survives_pickling_and_tells_scenes_apart():
    import pickle
    from gpis_addon.geometry.mesh_sdf import MIN_RESOLUTION, MeshSDF
    from gpis_addon.geometry.means import AffineMean
    from test_mesh_sdf import box_mesh
    v, t = box_mesh(0.5)
    mesh = [GPIS(AffineMean(MeshSDF(v, t, resolution=MIN_RESOLUTION), 1.0, 0.0),
                 SquaredExponential(0.05, 0.3))]
    key = parts.fingerprint(mesh, camera(), shading())
    copy = pickle.loads(pickle.dumps(mesh))
    assert parts.fingerprint(copy, camera(), shading()) == key
    # building the nearest-triangle search on first use does not change the scene
    copy[0].mean.inner.exact_value(np.zeros((1, 3)))
    assert parts.fingerprint(copy, camera(), shading()) == key
    v2, _ = box_mesh(0.51)
    other = [GPIS(AffineMean(MeshSDF(v2, t, resolution=MIN_RESOLUTION), 1.0, 0.0),
                  SquaredExponential(0.05, 0.3))]
    assert parts.fingerprint(other, camera(), shading()) != key
    assert parts.fingerprint(mesh, camera(9, 6), shading()) != key
    assert parts.fingerprint(sphere(), camera(), None) != parts.fingerprint(
        sphere(radius=1.0 + 1e-12), camera(), None)


def test_a_small_render_starts_no_more_processes_than_pieces(monkeypatch):
    """On 8 processes a one-piece render runs in this process (stoppable inside
    its march, as a one-process render); a part's settings leave out the stop
    callback, so parts rendered so and on many processes merge."""
    from gpis_addon import workers
    asked = []
    real = workers.ordered_map

    def recorded(task, pieces, n, **options):
        asked.append(n)
        return real(task, pieces, n, **options)

    monkeypatch.setattr(workers, "ordered_map", recorded)
    one = render((0, 2), workers=8, should_stop=lambda: False)
    assert asked == [1]
    other = render((0, 2), workers=1)
    assert one.sums.identity == other.sums.identity
    assert "should_stop" not in one.sums.identity["gpis/settings"]
    for name in PLAIN:
        np.testing.assert_array_equal(one.passes[name], other.passes[name])
