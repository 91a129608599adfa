"""Autofocus: focus measures of integrals (`measures`) and the search for the sharpest focal surface
(`search`, the pipeline), in stages: `options` (the frozen `AutofocusOptions`), `evaluation` (the views that
are scored), `sweep`, `peaks`, `refine`, `polish` and `result`; `scoring`, `parameters`, `geometry`, `roi` and
`errors` hold what they share."""
