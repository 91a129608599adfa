"""Input and output: image files and atomic outputs (`files`), recordings in the AOS and manifest formats
(`recordings`), occlusion masks (`masks`), and the configs that travel with the package (`resources`)."""
