"""Pose refinement by focusing: per-image pose corrections that make the views agree on the focal surface
(`refine`, the pipeline), with its `options`, the reparameterisation of the corrections (`corrections`), the
per-view samples and residuals (`objective`), the solvers (`solve`) and the `report`."""
