"""The GP's mean: analytic signed distances, the mesh signed distance grid
and the band culling that clips rays to where the surface can be."""
