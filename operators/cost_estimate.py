"""Render properties > GPIS > Estimate Cost: the GP samples and time of a render.

The operator reads the scene as the render would, builds the signed distance
grids and estimates the render's cost with ``gpis_addon.render.cost``
(GP samples from the step rule along probe rays, seconds from a constant
measured on this kind of machine). The estimate, with the settings it was
made for, is kept on the scene (``gpis_cost_estimate``) and drawn in the
panel; a render whose estimate is above an hour is refused when it starts.
"""

import bpy

from ..gpis_addon.render.cost import estimate_render_cost
from ..gpis_addon.validation import ArgumentError
from .render_job import MAX_RENDER_SECONDS, read_job
from .scene_reading import SceneError

ESTIMATE_KEY = "gpis_cost_estimate"


def describe_settings(options):
    setting = f"eta {options.eta:g}" if options.method == "adaptive" else f"N {options.n_steps}"
    return f"{options.samples} samples, {options.method} {setting}"


def stored_estimate(scene):
    """The text of the scene's last estimate, or None."""
    return scene.get(ESTIMATE_KEY)


class GPIS_OT_estimate_cost(bpy.types.Operator):
    """Build the signed distance grids and estimate the GP samples and time of a
    render with the current settings"""

    bl_idname = "gpis.estimate_cost"
    bl_label = "Estimate Cost"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        scene = context.scene
        try:
            job = read_job(context, output=False)
            fields = job.build_fields()
            options = job.options
            cost = estimate_render_cost(fields, job.camera, options.samples,
                                        method=options.method, eta=options.eta,
                                        n_steps=options.n_steps, workers=options.workers)
        except SceneError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except ArgumentError as exc:
            self.report({"ERROR"}, f"GPIS render: {exc}")
            return {"CANCELLED"}
        text = f"{cost.describe()} ({describe_settings(job.options)})"
        scene[ESTIMATE_KEY] = text
        level = "WARNING" if cost.seconds > MAX_RENDER_SECONDS else "INFO"
        suffix = "; above the limit, the render would be refused" if level == "WARNING" else ""
        self.report({level}, f"GPIS render: {text}{suffix}")
        return {"FINISHED"}


CLASSES = (GPIS_OT_estimate_cost,)
