"""Rendering: the camera, lights, materials, the shading integrator, the
passes of a render and the multilayer OpenEXR file."""
