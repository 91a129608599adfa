"""Procedural occluded scenes: the scene description and its TOML form (`model`), the renderer, ground truth and
`simulate` (`render`), and small synthetic recordings for tests (`synthetic`)."""
