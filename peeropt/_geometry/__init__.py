"""Geometry: cameras and poses (`cameras`), focal surfaces (`surfaces`) and peering motions, the camera offsets
a robot sweeps (`motions`). Pure JAX, no I/O."""
