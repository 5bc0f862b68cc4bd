"""Resource limits shared by the render, the realization sampler and the Blender layer."""

# Bytes a render or a realization grid may hold in memory unless told otherwise.
MEMORY_LIMIT = 4 * 2**30
