"""Input and output: image files and atomic outputs (`files`), recordings in the AOS and manifest formats
(`recordings`), occlusion masks (`masks`), camera motions read from files (`motion_files`), and the configs that
travel with the package (`resources`)."""
