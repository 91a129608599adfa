"""Shared fixtures: the real F0 recording (skipped when ../shared is absent) and small synthetic scenes."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Keep tests on one CPU device unless a test asks for more (in a subprocess).
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Strict JAX at test time: an implicit rank promotion (adding (N, 3) and (3,)) is an error, so every broadcast
# in the library is written out. Set before jax is imported; subprocesses of the tests inherit it.
os.environ.setdefault("JAX_NUMPY_RANK_PROMOTION", "raise")

import jax  # noqa: E402  (a plugin may have imported it before the variable was set: set the flag too)

jax.config.update("jax_numpy_rank_promotion", os.environ["JAX_NUMPY_RANK_PROMOTION"])

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
F0 = SHARED / "data" / "aos_f0"


@pytest.fixture(scope="session")
def f0_dir() -> Path:
    if not (F0 / "poses" / "poses.json").is_file():
        pytest.skip(f"the shared F0 recording is not at {F0} (only CI and developers have ../shared)")
    return F0


@pytest.fixture(scope="session")
def f0_recording(f0_dir):
    import peeropt

    return peeropt.load_recording(f0_dir, fov_deg=50.815)
