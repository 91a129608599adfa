"""JAX's persistent compilation cache for every command: compiled programs kept on disk, so that a later run
loads them instead of compiling again.

Why: on the CPU most of a command's first call is compilation. Measured on the 2-core development VM for one
procedural recording in fresh processes: `autofocus` 3.9 s without the cache and 2.3 s with it warm,
`integrate` 0.33 s and 0.11 s (BENCHMARKS.md, "First calls"). The planner's many small compilations add up
the same way (47-54 s against 23 s for `peeropt plan`).

The directory is $PEEROPT_COMPILE_CACHE, else $XDG_CACHE_HOME/peeropt/jax (default ~/.cache/peeropt/jax);
PEEROPT_COMPILE_CACHE=off turns it off. A cache JAX is already configured with (JAX_COMPILATION_CACHE_DIR, or
the caller's `jax.config`) is kept.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = ["enable_compile_cache"]


def enable_compile_cache(command: str = "") -> str | None:
    """Turn the persistent compilation cache on (see the module docstring); returns the directory in use, or
    None. `command` names the command in the message printed when the directory cannot be made."""
    import jax

    current = jax.config.jax_compilation_cache_dir
    if current:
        return current
    choice = os.environ.get("PEEROPT_COMPILE_CACHE", "")
    if choice.lower() in ("off", "0", "none"):
        return None
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    path = Path(choice) if choice else root / "peeropt" / "jax"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        name = f"peeropt {command}" if command else "peeropt"
        print(f"{name}: no compilation cache ({path}: {exc})", file=sys.stderr)
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # the many small ones add up too
    return str(path)
