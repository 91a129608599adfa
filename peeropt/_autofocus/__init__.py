"""Autofocus: focus measures of integrals (`measures`) and the search for the sharpest focal surface
(`search`)."""
