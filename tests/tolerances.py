"""One home for the test tolerances; a test that loosens one says why where it does."""

# float32 integration of exactly representable samples (integer-pixel disparities): rounding only.
EXACT_F32 = 1e-5
# The foundation issue's bar for a focused textured plane under general homographies (bilinear sampling of a
# band-limited texture): relative error on covered pixels.
FOCUSED_REL = 1e-3
# Finite-difference gradient checks in float64 (central differences, step 1e-6).
GRAD_REL = 1e-4
# eager vs jit vs vmap of the same float32 computation (XLA may fuse and reorder sums).
TRANSFORM_F32 = 1e-5
# Recomputing a float64 pose from float32 storage.
POSE_F32 = 1e-6
