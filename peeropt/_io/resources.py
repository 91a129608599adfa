"""The configs that travel with peeropt: the study's scene and robot TOMLs, found by name.

One source of truth: `configs/scenes/` and `configs/robots/` of the repository. A built wheel carries copies of
them under `peeropt/_data/` (made by the build step in setup.py); a source checkout, editable installs included,
reads the repository's own files. The MJCF models the robot configs name live in `peeropt/assets/`.

`resolve_config("scenes", "fence_foliage")` gives the path of that config; a value that names an existing file,
or has a directory part or a suffix, is taken as a path as it is.
"""

from __future__ import annotations

import importlib.resources
import os
from pathlib import Path

from .._errors import PeeroptError

__all__ = ["CONFIG_KINDS", "ConfigNotFoundError", "config_dirs", "config_names", "config_path", "resolve_config"]

CONFIG_KINDS = ("scenes", "robots")
_PACKAGE = Path(__file__).resolve().parents[1]  # peeropt/
_CHECKOUT_CONFIGS = _PACKAGE.parent / "configs"


class ConfigNotFoundError(PeeroptError, FileNotFoundError):
    """A config named by the user is neither a file nor one of the configs peeropt carries."""


def _check_kind(kind: str) -> None:
    if kind not in CONFIG_KINDS:
        raise ValueError(f"config kind must be one of {CONFIG_KINDS}, got {kind!r}")


def config_dirs(kind: str) -> list[Path]:
    """Where configs of `kind` are looked up, in order: the installed package's copies, then the checkout's."""
    _check_kind(kind)
    dirs = []
    packaged = importlib.resources.files("peeropt") / "_data" / kind
    if packaged.is_dir():
        dirs.append(Path(os.fspath(packaged)))
    if (_CHECKOUT_CONFIGS / kind).is_dir():
        dirs.append(_CHECKOUT_CONFIGS / kind)
    return dirs


def config_names(kind: str) -> list[str]:
    """The names of the configs of `kind` that can be given without a path."""
    return sorted({p.stem for d in config_dirs(kind) for p in d.glob("*.toml")})


def config_path(kind: str, name: str) -> Path:
    """The TOML file of the config `name` of `kind` ("scenes" or "robots")."""
    for d in config_dirs(kind):
        p = d / f"{name}.toml"
        if p.is_file():
            return p
    names = ", ".join(config_names(kind)) or "none found"
    raise ConfigNotFoundError(f"no {kind[:-1]} config named {name!r} (known: {names})")


def _is_bare_name(value: str) -> bool:
    p = Path(value)
    return p.name == value and not p.suffix and value not in ("", ".", "..")


def resolve_config(kind: str, value: str | os.PathLike) -> Path:
    """A config path from a path or a bare name: an existing file or anything with a directory part or suffix
    is returned as a path; a bare name (`fence_foliage`) is looked up with `config_path`."""
    _check_kind(kind)
    text = os.fspath(value)
    if _is_bare_name(text) and not Path(text).is_file():
        return config_path(kind, text)
    return Path(text)
