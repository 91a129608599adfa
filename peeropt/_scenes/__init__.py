"""Procedural occluded scenes: the scene description and its TOML form (`model`), the baked scene the renderer
reads (`baked`) and how a scene is baked and calibrated (`bake`), ray tracing (`raytrace`), rendering of views
(`render`), ground truth (`truth`), recordings of a scene along a motion (`simulate`), and small synthetic
recordings for tests (`synthetic`)."""
