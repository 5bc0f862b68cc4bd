"""``gpis.error_report``: the error-against-run-time study of the scene.

The scene camera and GPIS objects are read as for ``gpis.render_passes``
(``scene_reading``, ``RenderJob.build_fields``), and with *Passes* Auto or
Combined also the lights and world (``scene_lighting``): the study then
measures the Combined pass when the renderer has it and the scene emits
light, otherwise Alpha and Depth. The study itself is
``gpis_addon.study.run_study`` on a copy of the camera resized to
``resolution`` pixels along its longer side. It runs like the render: in a
worker thread with progress in the status bar from the UI (Esc stops it and
keeps the rows measured), synchronously in background mode and from
scripts; it shares the render operator's worker and modal loop
(``render_operator.JobOperator``).
The panel *Render properties > GPIS > Error Report* runs it with the
default settings and lists the last ratios.

Outputs: ``study.csv``, ``ratios.csv``, ``summary.md`` and, when matplotlib
can be imported (Blender does not ship it), ``study.png`` in
``output_dir``; the plot is also baked into the image ``GPIS Error
Report``. The equal-time ratios are stored on the scene as the custom
property ``gpis_error_report``.
"""

import os
import re
from dataclasses import dataclass

import bpy
import numpy as np
from bpy.props import EnumProperty, FloatProperty, IntProperty, StringProperty

from ..gpis_addon.study import outputs as study_outputs
from ..gpis_addon.study import run as study
from ..gpis_addon.validation import ArgumentError
from .render_job import RenderJob, read_sdf_resolution
from .properties import _BLEND_RELATIVE_PATH
from .render_operator import GPIS_OT_render_passes, JobOperator
from .scene_lighting import read_shading
from .scene_reading import (SceneError, absolute_path, check_memory, read_camera,
                            read_gpis_objects, prepare_folder,
                            require_no_file_in_the_way)

REPORT_PROPERTY = "gpis_error_report"
PLOT_IMAGE = "GPIS Error Report"
OWNER = "GPIS error report"


@dataclass
class StudyOutcome:
    result: object      # gpis_addon.study.run.StudyResult
    paths: dict         # gpis_addon.study.outputs.write_outputs
    plot: object        # float32 RGBA (H, W, 4), row 0 at the top, or None


@dataclass
class StudyJob(RenderJob):
    """A ``RenderJob`` whose ``run`` is the study (same scene values and fields)."""

    study_options: object = None    # gpis_addon.study.run.StudyOptions
    output_dir: str = ""
    title: str = ""

    def run(self, progress=None):
        fields = self.build_fields()
        result = study.run_study(fields, self.camera, self.study_options, progress=progress,
                                 report=self.set_status, title=self.title, shading=self.shading)
        self.set_status("writing the tables")
        try:
            paths = study_outputs.write_outputs(result, self.output_dir)
        except OSError as exc:
            raise SceneError(f"{OWNER}: could not write into '{self.output_dir}': {exc}") from None
        plot = study_outputs.plot_rgba(result) if paths["plot"] else None
        return StudyOutcome(result, paths, plot)


def _numbers(label, text, kind):
    try:
        return tuple(kind(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise SceneError(f"{OWNER}: {label} must be comma-separated numbers, "
                         f"got {text!r}") from None


def read_output_dir(text):
    """Absolute output folder, a folder or none yet (``prepare_folder`` makes and tests it)."""
    text = text.strip()
    if not text:
        raise SceneError(f"{OWNER}: the output folder is empty")
    path = absolute_path(OWNER, text, "the output folder")
    if os.path.exists(path) and not os.path.isdir(path):
        raise SceneError(f"{OWNER}: the output folder '{path}' is a file")
    require_no_file_in_the_way(OWNER, path)
    return path


def read_study_shading(scene, view_layer, depsgraph, objects, mode):
    """The ``Shading`` the study renders the Combined pass with, or None for Alpha and Depth.

    ``mode`` "AUTO" (Combined when the scene emits
    light), "COMBINED" (a SceneError when it cannot be) or "ALPHA_DEPTH".
    """
    if mode == "ALPHA_DEPTH":
        return None
    try:
        shading = read_shading(scene, view_layer, depsgraph, objects)
    except SceneError as exc:
        if mode == "AUTO":
            raise SceneError(f"{exc} (or set the error report's Passes to Alpha and Depth)") \
                from None
        raise
    if any(light.emits for light in shading.lights) or np.any(shading.world > 0.0):
        return shading
    if mode == "COMBINED":
        raise SceneError(f"{OWNER}: the scene emits no light, so its Combined pass is black "
                         "(add a light or a world colour, or study Alpha and Depth)")
    return None


# The study options by the labels of the operator's settings: the core's
# errors name the option (``etas[1] must lie strictly between 0 and 1``).
OPTION_LABELS = {"sample_counts": "Sample Counts", "etas": "Eta Values", "n_steps": "N Values",
                 "reference_batches": "Reference Batches",
                 "reference_batch_samples": "Reference Batch Samples",
                 "reference_eta": "Reference Eta", "crop_size": "Crop Size", "seed": "Seed",
                 "longest_side": "Resolution"}
_OPTION_NAME = re.compile(r"\b(" + "|".join(OPTION_LABELS) + r")\b(?:\[(\d+)\])?")


def labelled(message):
    """``message`` with each study option named by its label (``Eta Values (value 2)``)."""
    def label(match):
        which = "" if match.group(2) is None else f" (value {int(match.group(2)) + 1})"
        return OPTION_LABELS[match.group(1)] + which
    return _OPTION_NAME.sub(label, message)


def read_study_job(context, props):
    """Read the scene and the operator's settings; SceneError before anything changes."""
    scene = context.scene
    depsgraph = context.evaluated_depsgraph_get()
    try:
        options = study.StudyOptions(
            sample_counts=_numbers("Sample Counts", props.sample_counts, int),
            etas=_numbers("Eta Values", props.etas, float),
            n_steps=_numbers("N Values", props.n_steps, int),
            reference_batches=int(props.reference_batches),
            reference_batch_samples=int(props.reference_batch_samples),
            reference_eta=float(props.reference_eta), crop_size=int(props.crop_size),
            reference_method=props.reference_method.lower(), clock=props.clock.lower(),
            seed=int(props.seed))
        camera = study.resized_camera(read_camera(scene, depsgraph), int(props.resolution))
        if camera.width * camera.height < study.MIN_PIXELS:
            raise SceneError(f"{OWNER}: Resolution {props.resolution} gives {camera.width} x "
                             f"{camera.height} pixels; the study needs at least {study.MIN_PIXELS} "
                             "for its standard errors")
    except SceneError:
        raise
    except ArgumentError as exc:  # the core names the offending setting
        raise SceneError(f"{OWNER}: {labelled(str(exc))}") from None
    output_dir = read_output_dir(props.output_dir)
    sdf_resolution = read_sdf_resolution(scene.gpis_render)
    objects = read_gpis_objects(scene, context.view_layer, depsgraph)
    shading = read_study_shading(scene, context.view_layer, depsgraph, objects, props.passes)
    passes = study.study_passes(shading is not None)
    check_memory(camera, passes, sdf_resolution, len(objects))
    if options.n_steps:
        # The uniform rows' covariances grow as N^2: the largest N is refused
        # here, naming the option, rather than after the rows before it.
        largest = max(options.n_steps)
        try:
            check_memory(camera, passes, sdf_resolution, len(objects), n_steps=largest)
        except SceneError as exc:
            reason = str(exc).removeprefix("GPIS render settings: ")
            raise SceneError(f"{OWNER}: N Values (value {largest}): {reason}") from None
    title = (f"{os.path.basename(bpy.data.filepath) or scene.name}: "
             f"{', '.join(o.name for o in objects)}, {camera.width} x {camera.height}")
    created = prepare_folder(OWNER, output_dir)  # last: nothing is created on another error
    return StudyJob(camera, objects, None, sdf_resolution, None, shading, study_options=options,
                    output_dir=output_dir, title=title, created_folders=created)


def bake_plot(rgba):
    """The plot (RGBA, row 0 at the top) into the sRGB byte image ``GPIS Error Report``."""
    h, w, _ = rgba.shape
    image = bpy.data.images.get(PLOT_IMAGE)
    if image is not None and (tuple(image.size) != (w, h) or image.source != "GENERATED"):
        bpy.data.images.remove(image)
        image = None
    if image is None:
        image = bpy.data.images.new(PLOT_IMAGE, w, h, alpha=True)
    image.pixels.foreach_set(np.ascontiguousarray(rgba[::-1], dtype=np.float32).ravel())
    image.update()
    return image


def report_property(outcome):
    """The custom property stored on the scene: outputs and equal-time ratios.

    Per pass measured, the ratios of the corrected MSE on the study's clock
    (``clock``): ``budget_s``,
    ``uniform_over_adaptive``, ``best_adaptive``, ``best_uniform`` (lists in
    budget order, empty when no budget is covered by both methods).
    """
    result, paths = outcome.result, outcome.paths
    value = dict(csv=paths["csv"], ratios_csv=paths["ratios"], summary=paths["summary"],
                 plot=paths["plot"] or "", rows=len(result.rows), cancelled=result.cancelled,
                 passes=list(result.passes), clock=result.clock)
    for name in result.passes:
        ratios = study_outputs.headline_ratios(result, name)
        value[name] = {key: [r[key] for r in ratios] for key in
                       ("budget_s", "uniform_over_adaptive", "best_adaptive", "best_uniform")}
    return value


def store_report(scene, outcome, elapsed):
    """Store the property, bake the plot; returns the report ``(level, message)``."""
    scene[REPORT_PROPERTY] = report_property(outcome)
    if outcome.plot is not None:
        bake_plot(outcome.plot)
    result = outcome.result
    headline = study_outputs.headline_ratios(result, result.passes[0])
    if headline:
        ratio = ", ".join(f"{r['uniform_over_adaptive']:.3g}x at {r['budget_s']:.3g} s"
                          for r in headline)
        summary = f"equal-time {result.passes[0]} MSE, uniform / adaptive: {ratio}"
    else:
        summary = "no time budget covered by both methods"
    stopped = " (stopped early)" if result.cancelled else ""
    plot = "" if outcome.plot is not None else f"; {outcome.paths['note']}"
    level = "WARNING" if result.cancelled or outcome.plot is None else "INFO"
    return level, (f"GPIS error report{stopped}: {len(result.rows)} rows in {elapsed:.1f} s, "
                   f"{summary} -> {outcome.paths['csv']}{plot}")


class GPIS_OT_error_report(JobOperator, bpy.types.Operator):
    """Measure the MSE of adaptive and uniform marching against run time on the scene"""

    bl_idname = "gpis.error_report"
    bl_label = "GPIS Error Report"
    bl_options = {"REGISTER", "UNDO"}

    _running = False

    output_dir: StringProperty(
        name="Output Folder", description="Folder of study.csv, ratios.csv, summary.md, study.png",
        default="//gpis_error_report", subtype="DIR_PATH", options=_BLEND_RELATIVE_PATH)
    resolution: IntProperty(
        name="Resolution", description="Pixels along the longer image side of the study",
        default=64, min=4, soft_max=256)
    sample_counts: StringProperty(
        name="Sample Counts", description="Increasing samples per pixel of the rows",
        default="1,2,4,8,16")
    etas: StringProperty(name="Eta Values", description="Adaptive settings",
                         default="0.1,0.01,0.001,0.0001")
    n_steps: StringProperty(name="N Values", description="Uniform settings", default="8,16,32,64")
    reference_batches: IntProperty(
        name="Reference Batches", description="Independent batches of the reference", default=8,
        min=2)
    reference_batch_samples: IntProperty(
        name="Reference Batch Samples", description="Samples per pixel of each reference batch",
        default=16, min=1)
    reference_eta: FloatProperty(
        name="Reference Eta", description="Eta of the reference's adaptive marcher",
        default=1e-6, min=1e-12, max=0.5, precision=8)
    reference_method: EnumProperty(
        name="Reference Marcher", description="Conservative marcher of the reference; the "
        "other one checks it on a crop",
        items=(("ADAPTIVE", "Adaptive", "Adaptive at Reference Eta with a fine step floor"),
               ("UNIFORM", "Dense Uniform", "Uniform with points at 1/16 of the lengthscale")),
        default="ADAPTIVE")
    crop_size: IntProperty(
        name="Crop Size", description="Side of the dense uniform check of the reference "
        "(0: no check)", default=16, min=0)
    clock: EnumProperty(
        name="Clock", description="Time of the curves and the equal-time ratios",
        items=(("WALL", "Wall", "Elapsed time"),
               ("CPU", "CPU", "CPU time of the thread that renders (not inflated by other "
                "programs, Blender's interface or idle BLAS threads)")),
        default="WALL")
    passes: EnumProperty(
        name="Passes", description="Passes whose error is measured",
        items=(("AUTO", "Auto", "Combined when the scene emits light, otherwise Alpha and Depth"),
               ("COMBINED", "Combined", "The shaded image (lights, world and bounces of the "
                "GPIS render settings)"),
               ("ALPHA_DEPTH", "Alpha and Depth", "Coverage and depth, no shading")),
        default="AUTO")
    seed: IntProperty(name="Seed", description="Random seed of the study", default=0, min=0)

    _busy_message = "A GPIS render or error report is already running"

    @classmethod
    def _busy(cls):
        return cls._running or GPIS_OT_render_passes._running

    def _read(self, context):
        self._scene = context.scene
        return read_study_job(context, self)

    def _finish(self, job, outcome, elapsed):
        level, message = store_report(self._scene, outcome, elapsed)
        self.report({level}, message)
        return {"FINISHED"}


class RENDER_PT_gpis_error_report(bpy.types.Panel):
    """Render properties > GPIS > Error Report: run the study, show its last ratios."""

    bl_label = "Error Report"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "render"
    bl_parent_id = "RENDER_PT_gpis"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        layout.operator(GPIS_OT_error_report.bl_idname, icon="GRAPH")
        stored = context.scene.get(REPORT_PROPERTY)
        if stored is None:
            return
        col = layout.column(align=True)
        for name in stored["passes"]:
            for budget, ratio in zip(stored[name]["budget_s"],
                                     stored[name]["uniform_over_adaptive"]):
                col.label(text=f"{name}: uniform / adaptive MSE {ratio:.3g} at {budget:.3g} s")
        col.label(text=f"Table: {stored['csv']}")


CLASSES = (GPIS_OT_error_report, RENDER_PT_gpis_error_report)
