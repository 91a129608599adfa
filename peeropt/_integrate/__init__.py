"""The synthetic-aperture integrator: the public functions and the choice of backend (`api`), and its backends:
the XLA samplers (`xla`), the numba CPU kernel (`cpu`) and the Pallas GPU kernel (`pallas`)."""
