"""Helpers shared by the experiment scripts: configs, shared data, atomic figure outputs."""

from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs" / "experiments"
FIGURES = REPO / "figures"


def load_config(name_or_path: str | os.PathLike) -> dict:
    """A config by name (configs/experiments/NAME.toml) or path."""
    p = Path(name_or_path)
    if not p.suffix:
        p = CONFIGS / f"{p}.toml"
    with open(p, "rb") as f:
        return tomllib.load(f)


def shared_data(subdir: str) -> Path | None:
    """`../shared/data/<subdir>` beside the repository, or $PEEROPT_SHARED_DATA/<subdir>, if present."""
    roots = [os.environ.get("PEEROPT_SHARED_DATA"), REPO.parent / "shared" / "data"]
    for r in roots:
        if r and (Path(r) / subdir).is_dir():
            return Path(r) / subdir
    return None


def save_figure(fig, path: Path) -> None:
    """Save a matplotlib figure atomically."""
    from peeropt import atomic_path

    with atomic_path(path, force=True) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format=path.suffix.lstrip("."))


def save_json(data, path: Path) -> None:
    from peeropt import atomic_path

    with atomic_path(path, force=True) as tmp:
        tmp.write_text(json.dumps(data, indent=2))
