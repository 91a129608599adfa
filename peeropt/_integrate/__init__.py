"""The synthetic-aperture integrator: the public functions (`api`), the method names and the rules that pick a
backend for a call (`dispatch`), and the backends: the XLA samplers (`xla`), the numba CPU kernels (`cpu`) and
the Pallas GPU kernel (`pallas`)."""
