"""Render properties > GPIS > Estimate Cost: the GP samples and time of a render.

The operator reads the scene as the render would, builds the signed distance
grids and estimates the render's cost with ``gpis_addon.render.cost``
(GP samples from the step rule along probe rays, seconds from a constant
measured on this kind of machine). The estimate, with the settings it was
made for, is kept on the scene (``gpis_cost_estimate``) and drawn in the
panel; a render whose estimate is above an hour is refused when it starts.
"""

import bpy

from ..gpis_addon.geometry.sdf_cache import grid_bytes
from ..gpis_addon.render.cost import estimate_render_cost
from ..gpis_addon.validation import ArgumentError
from .render_job import MAX_RENDER_SECONDS, SDF_GRIDS, BuildStopped, read_job
from .render_operator import JobOperator
from .scene_reading import SceneError

ESTIMATE_KEY = "gpis_cost_estimate"


def describe_settings(options):
    setting = f"eta {options.eta:g}" if options.method == "adaptive" else f"N {options.n_steps}"
    return f"{options.samples} samples, {options.method} {setting}"


def stored_estimate(scene):
    """The text of the scene's last estimate, or None."""
    return scene.get(ESTIMATE_KEY)


class EstimateJob:
    """The estimate of a ``RenderJob``: its grids are built (the render reuses them
    from ``SDF_GRIDS``), then its cost is estimated. ``run`` returns the
    ``RenderCost`` and the seconds of the grids the cache does not keep (larger
    than it), which the render builds again."""

    def __init__(self, render_job, scene_name):
        self.render_job = render_job
        self.scene_name = scene_name

    @property
    def warnings(self):
        return self.render_job.warnings

    def get_status(self):
        return self.render_job.get_status()

    def run(self, progress=None):
        job = self.render_job
        fields = job.build_fields(progress)
        rebuilt = sum(f.mean.inner.build_seconds for f in fields
                      if grid_bytes(f.mean.inner) > SDF_GRIDS.max_bytes)
        options = job.options
        job.set_status("estimating the cost")
        try:
            cost = estimate_render_cost(fields, job.camera, options.samples, method=options.method,
                                        eta=options.eta, n_steps=options.n_steps, workers=options.workers)
        except ArgumentError as exc:
            raise SceneError(f"GPIS render: {exc}") from None
        return cost, rebuilt


class GPIS_OT_estimate_cost(JobOperator, bpy.types.Operator):
    """Build the signed distance grids and estimate the GP samples and time of a
    render with the current settings"""

    bl_idname = "gpis.estimate_cost"
    bl_label = "Estimate Cost"
    bl_options = {"REGISTER", "UNDO"}

    _running = False
    _busy_message = "A GPIS cost estimate is already running"

    def _read(self, context):
        return EstimateJob(read_job(context, output=False), context.scene.name)

    def _failed(self, job, error):
        if isinstance(error, BuildStopped):
            self.report({"WARNING"}, "GPIS: Estimate Cost stopped while building the signed distance grids")
            return {"CANCELLED"}
        return super()._failed(job, error)

    def _finish(self, job, result, elapsed):
        cost, rebuilt = result
        text = f"{cost.describe()} ({describe_settings(job.render_job.options)})"
        if rebuilt > 0.0:
            text += (f"; its signed distance grids, too large to keep between renders, are built "
                     f"again by each render: {rebuilt:.3g} s more")
        scene = bpy.data.scenes.get(job.scene_name)
        if scene is not None:
            scene[ESTIMATE_KEY] = text
        level = "WARNING" if cost.seconds > MAX_RENDER_SECONDS else "INFO"
        suffix = "; above the limit, the render would be refused" if level == "WARNING" else ""
        self.report({level}, f"GPIS render: {text}{suffix}")
        return {"FINISHED"}


CLASSES = (GPIS_OT_estimate_cost,)
