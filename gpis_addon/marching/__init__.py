"""Ray marching through a GPIS: the adaptive marcher, the uniform baseline,
normals at the hits, secondary-ray memory and the public ``march``."""
