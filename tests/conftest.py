"""Shared fixtures: the real F0 recording (skipped when ../shared is absent) and small synthetic scenes."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

# Keep tests on one CPU device unless a test asks for more (in a subprocess).
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Strict JAX at test time: an implicit rank promotion (adding (N, 3) and (3,)) is an error, so every broadcast
# in the library is written out. Set before jax is imported; subprocesses of the tests inherit it.
os.environ.setdefault("JAX_NUMPY_RANK_PROMOTION", "raise")

import jax  # noqa: E402  (a plugin may have imported it before the variable was set: set the flag too)

jax.config.update("jax_numpy_rank_promotion", os.environ["JAX_NUMPY_RANK_PROMOTION"])

# One on-disk compilation cache for the test processes (both xdist workers, the command-line subprocesses,
# which inherit the variable): a kernel at a shape another process compiled already is loaded, not compiled.
# The in-process jit cache is untouched (tests/test_traces.py counts its compilations). Every program is kept,
# the small ones too (as the commands keep them, peeropt/_cli/compile_cache.py): the robot's and the planner's
# eager steps compile hundreds of programs under 0.2 s each, 13 of the tiny reach experiment's 74 s.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    import tempfile

    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(Path(tempfile.gettempdir()) / f"peeropt-tests-jax-{os.getuid()}")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))

# Strict annotations at test time: every function and class of peeropt checks its annotations (jaxtyping's
# dtypes and shapes, with axis names consistent across one call's arguments; the other types as PEP 484 reads
# them, an int where a float is annotated) with beartype when it is called. Left out: the numba and Triton
# kernel modules (those compilers take the functions themselves), and the robot and planner packages, whose
# many small eager calls made their tests about 15 % slower checked (their annotations passed the checks).
# The hook instruments only modules imported after it, and pytest has imported peeropt already (to resolve the
# `error::peeropt.PeeroptWarning` filter in pyproject.toml), so peeropt is imported again under the hook:
# every module but `peeropt._errors`, which keeps the warning class that pytest's filter holds.
# tests/test_api.py checks that the hook is active. Subprocesses the tests start are not checked.
import jaxtyping  # noqa: E402

_PACKAGE = Path(__file__).resolve().parents[1] / "peeropt"
_UNCHECKED = {"peeropt._errors", "peeropt._integrate.cpu", "peeropt._integrate.pallas",
              "peeropt._integrate.triton_source", "peeropt._autofocus.spread_cpu"}
_UNCHECKED_PACKAGES = ("peeropt._planning", "peeropt._robot")
_CHECKED = sorted(
    name
    for name in (".".join(("peeropt",) + p.relative_to(_PACKAGE).with_suffix("").parts) for p in _PACKAGE.rglob("*.py"))
    if not name.endswith("__init__") and name not in _UNCHECKED and not name.startswith(_UNCHECKED_PACKAGES)
)
for _name in [n for n in sys.modules if (n == "peeropt" or n.startswith("peeropt.")) and n != "peeropt._errors"]:
    del sys.modules[_name]
jaxtyping.install_import_hook(_CHECKED, "beartype.beartype(conf=beartype.BeartypeConf(is_pep484_tower=True))")


@pytest.fixture
def unchecked_annotations():
    """The annotation checks off for one test: for tests that pass deliberately mistyped arguments (a string
    where a bool is annotated) to check the PeeroptError a user gets, who runs without the checks."""
    before = jaxtyping.config.jaxtyping_disable
    jaxtyping.config.update("jaxtyping_disable", True)
    try:
        yield
    finally:
        jaxtyping.config.update("jaxtyping_disable", before)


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
