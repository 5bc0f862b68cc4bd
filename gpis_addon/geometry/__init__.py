"""The GP's mean: analytic signed distances (``means``), the mesh signed
distance grid (``mesh_sdf``, built from ``mesh_checks``, ``predicates``,
``triangle_distance``, ``winding`` and ``narrow_band``; timed by ``bench``;
kept between renders by ``sdf_cache``) and the band culling that clips rays
to where the surface can be (``culling``)."""
