"""Settings stored in the .blend: ``Object.gpis`` and ``Scene.gpis_render``.

An object with ``gpis.enabled`` is rendered as the GPIS
``f(x) = scale * sdf(x) + offset + g(x)``, ``g ~ GP(0, k)``, where ``sdf`` is
the signed distance to the object's evaluated mesh in world space and ``k`` the
chosen kernel with standard deviation ``sigma`` and lengthscale(s) ``l``.
Anisotropic lengthscales are measured along the object's local axes (rotated
with the object, not scaled by it).

Hard limits only keep values in their mathematical domain; the render
operator refuses zero, NaN or out-of-range values with a message naming the
setting.
"""

import bpy
from bpy.props import (
    BoolProperty,
    EnumProperty,
    FloatProperty,
    FloatVectorProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from ..gpis_addon.geometry.mesh_sdf import MIN_RESOLUTION
from ..gpis_addon.render.film import PASS_TABLE

KERNEL_ITEMS = (
    ("SQUARED_EXPONENTIAL", "Squared Exponential",
     "k(r) = sigma^2 exp(-r^2 / 2 l^2): infinitely smooth surfaces"),
    ("MATERN32", "Matérn 3/2",
     "Once differentiable realizations: rough surfaces"),
    ("MATERN52", "Matérn 5/2",
     "Twice differentiable realizations"),
    ("RATIONAL_QUADRATIC", "Rational Quadratic",
     "k(r) = sigma^2 (1 + r^2 / 2 alpha l^2)^-alpha: a mixture of lengthscales"),
)

METHOD_ITEMS = (
    ("ADAPTIVE", "Adaptive",
     "Online sampling with step sizes from the probabilistic bounds (eta)"),
    ("UNIFORM", "Uniform",
     "Baseline: N jointly drawn points per segment, first sign change"),
)

# Blender 4.5+ asks FILE_PATH properties to declare that "//" is allowed
# (it warns otherwise); older versions do not know the flag.
_BLEND_RELATIVE_PATH = (
    {"PATH_SUPPORTS_BLEND_RELATIVE"}
    if "is_path_supports_blend_relative" in bpy.types.Property.bl_rna.properties
    else set()
)

SURFACE_ITEMS = (
    ("DIFFUSE", "Diffuse", "Lambertian reflection of the colour"),
    ("MIRROR", "Mirror", "Perfect mirror about the sampled normals, tinted by the colour: "
                         "the realizations' random normals make the highlight"),
    ("MIX", "Mix", "Diffuse and mirror mixed by the Mirror Mix factor"),
)

MEMORY_ITEMS = (
    ("NONE", "None", "Shadow rays and bounces meet an independent realization "
                     "(a surface then shadows itself about half the time)"),
    ("RENEWAL", "Renewal", "Secondary rays are conditioned on f = 0 where they start"),
    ("RENEWAL_PLUS", "Renewal+", "Conditioned on f = 0 and on the slope of the sampled "
                                 "gradient along the new ray"),
    ("GLOBAL", "Global", "Conditioned on the values drawn on the previous ray segment too"),
)
# MEMORY_ITEMS identifier -> gpis_addon.marching.memory model name.
MEMORY_MODELS = {"NONE": "none", "RENEWAL": "renewal", "RENEWAL_PLUS": "renewal+",
                 "GLOBAL": "global"}

# Pass name in the core -> its switch in GPISRenderSettings, one per row of the core's table.
PASS_PROPERTIES = tuple((spec.name, spec.property_name) for spec in PASS_TABLE)


class GPISObjectSettings(bpy.types.PropertyGroup):
    """Per-object GPIS prior: kernel and affine mean of the mesh distance."""

    enabled: BoolProperty(
        name="GPIS",
        description="Render this mesh as a Gaussian process implicit surface",
        default=False,
    )
    kernel: EnumProperty(
        name="Kernel",
        description="Covariance kernel of the Gaussian process g",
        items=KERNEL_ITEMS,
        default="SQUARED_EXPONENTIAL",
    )
    sigma: FloatProperty(
        name="Sigma",
        description="Standard deviation of g (in the units of f); larger is noisier",
        default=0.05, min=0.0, soft_min=1e-4, soft_max=1.0, precision=4, step=0.1,
    )
    lengthscale: FloatProperty(
        name="Lengthscale",
        description="Correlation length of g in world units; smaller is finer detail",
        default=0.1, min=0.0, soft_min=1e-3, soft_max=10.0, precision=4, step=0.1,
        subtype="DISTANCE", unit="LENGTH",
    )
    anisotropic: BoolProperty(
        name="Anisotropic",
        description="Use one lengthscale per local axis of the object",
        default=False,
    )
    lengthscales: FloatVectorProperty(
        name="Lengthscales",
        description="Correlation lengths along the object's local X, Y and Z axes",
        size=3, default=(0.1, 0.1, 0.1), min=0.0, soft_min=1e-3, soft_max=10.0,
        precision=4, step=0.1, subtype="XYZ_LENGTH", unit="LENGTH",
    )
    rq_alpha: FloatProperty(
        name="Alpha",
        description="Shape parameter of the rational quadratic kernel "
                    "(large alpha tends to the squared exponential)",
        default=1.0, min=0.0, soft_min=0.05, soft_max=20.0, precision=3,
    )
    mean_scale: FloatProperty(
        name="Mean Scale",
        description="a in mu = a * sdf + b: steepness of the mean across the surface",
        default=1.0, min=0.0, soft_min=0.01, soft_max=10.0, precision=3,
    )
    mean_offset: FloatProperty(
        name="Mean Offset",
        description="b in mu = a * sdf + b: positive values shrink the surface",
        default=0.0, soft_min=-1.0, soft_max=1.0, precision=4, step=0.1,
    )
    color: FloatVectorProperty(
        name="Color",
        description="Surface colour of the object",
        size=3, default=(0.8, 0.8, 0.8), min=0.0, max=1.0, subtype="COLOR",
    )
    surface: EnumProperty(
        name="Surface",
        description="Material of the object in the Combined pass",
        items=SURFACE_ITEMS,
        default="DIFFUSE",
    )
    mirror_mix: FloatProperty(
        name="Mirror Mix",
        description="Fraction of mirror reflection (0 diffuse, 1 mirror), like Cycles' Mix "
                    "Shader of a Diffuse and a sharp Glossy BSDF",
        default=0.5, min=0.0, max=1.0, subtype="FACTOR",
    )


class GPISRenderSettings(bpy.types.PropertyGroup):
    """Per-scene settings of the GPIS pass renderer."""

    method: EnumProperty(
        name="Method",
        description="Ray marching method",
        items=METHOD_ITEMS,
        default="ADAPTIVE",
    )
    eta: FloatProperty(
        name="Eta",
        description="Adaptive marching: allowed probability of stepping over a "
                    "crossing per step (smaller is safer and slower)",
        default=1e-3, min=1e-12, max=0.5, soft_min=1e-8, soft_max=0.1, precision=6, step=0.01,
    )
    n_steps: IntProperty(
        name="N",
        description="Uniform marching: points per ray segment",
        default=32, min=2, soft_max=256,
    )
    n_max: IntProperty(
        name="Max Conditioning",
        description="Condition each value on at most this many previous values of its ray "
                    "(0 = the default window of 8, measured to keep the exact first-hit law; "
                    "a window bounds the cost of long rays)",
        default=0, min=0, soft_max=256,
    )
    samples: IntProperty(
        name="Samples",
        description="Samples per pixel, each on an independent realization",
        default=16, min=1, soft_max=1024,
    )
    seed: IntProperty(
        name="Seed",
        description="Random seed: the same seed and settings give the same passes",
        default=0, min=0,
    )
    max_bounces: IntProperty(
        name="Max Bounces",
        description="Combined pass: light bounces between GPIS objects after the camera hit "
                    "(0 = direct light only)",
        default=4, min=0, soft_max=16, max=128,
    )
    memory_model: EnumProperty(
        name="Memory",
        description="Combined pass: how shadow rays and bounces see the realization they leave",
        items=MEMORY_ITEMS,
        default="RENEWAL_PLUS",
    )
    output_path: StringProperty(
        name="Output",
        description="Multilayer OpenEXR file written after each render "
                    "(// is relative to the .blend; empty writes no file)",
        default="//gpis.exr",
        subtype="FILE_PATH",
        options=_BLEND_RELATIVE_PATH,
    )
    scheduler: StringProperty(
        name="Scheduler",
        description="Dask scheduler (tcp://host:8786, or a scheduler file) whose cluster "
                    "builds the signed distance grids and renders; empty uses this "
                    "computer's worker processes. Shown when the distributed package is "
                    "installed, ignored otherwise",
        default="",
    )
    sdf_resolution: IntProperty(
        name="SDF Resolution",
        description="Grid resolution of the mesh signed distance along the longest axis",
        default=128, min=MIN_RESOLUTION, soft_min=32, soft_max=256, max=1024,
    )

    def enabled_passes(self):
        """Core pass names switched on, in the fixed order of PASS_PROPERTIES."""
        return tuple(name for name, prop in PASS_PROPERTIES if getattr(self, prop))


for _spec in PASS_TABLE:
    GPISRenderSettings.__annotations__[_spec.property_name] = BoolProperty(
        name=_spec.label, description=_spec.description, default=_spec.default)



def _tag_owner(settings, context):
    """A changed setting tags its object or scene for the depsgraph: Blender does
    not for properties defined in Python, so the rendered viewport (which
    reads the evaluated scene on the next depsgraph update) would not see it."""
    owner = settings.id_data
    if isinstance(owner, bpy.types.Object):
        owner.update_tag(refresh={"OBJECT"})  # not its geometry, which no GPIS setting changes
    else:
        owner.update_tag()


def _tagging_owner(cls):
    """Every property of ``cls`` (still deferred) redefined with ``update=_tag_owner``."""
    for name, prop in cls.__annotations__.items():
        cls.__annotations__[name] = prop.function(**dict(prop.keywords, update=_tag_owner))


_tagging_owner(GPISObjectSettings)
_tagging_owner(GPISRenderSettings)

CLASSES = (GPISObjectSettings, GPISRenderSettings)


def register_properties():
    bpy.types.Object.gpis = PointerProperty(type=GPISObjectSettings)
    bpy.types.Scene.gpis_render = PointerProperty(type=GPISRenderSettings)


def unregister_properties():
    del bpy.types.Scene.gpis_render
    del bpy.types.Object.gpis
