"""`peeropt figures`: run the experiments of a source checkout and index their figures in figures/README.md."""

from __future__ import annotations

import datetime
import importlib
import json
import subprocess
import sys
import time
from pathlib import Path

from .._errors import PeeroptError

REPO = Path(__file__).resolve().parents[2]  # the checkout holding peeropt/


def _registry():
    if not (REPO / "experiments" / "registry.py").is_file():
        raise PeeroptError(f"no experiments/ beside the package ({REPO}): run peeropt figures from a source checkout")
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    return importlib.import_module("experiments.registry").FIGURES


def _commit() -> str:
    try:
        out = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=10)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _format(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def write_index(out_dir: Path, figures: dict) -> Path:
    """figures/README.md from the `<name>.meta.json` files the runs left (in registry order), with the text of
    `<name>.notes.md` (hand-written commentary) under each figure that has one."""
    from .._io.files import atomic_path

    parts = ["# Figures", "",
             "Made by `peeropt figures` (or `peeropt figures --only NAME`); each comes from the experiment script "
             "and config named under it. Numbers are those of the run that made the figure.", ""]
    for name, (module, config, caption) in figures.items():
        meta_file = out_dir / f"{name}.meta.json"
        if not meta_file.is_file():
            continue
        meta = json.loads(meta_file.read_text())
        parts += [f"## {name}", "", caption, ""]
        figure = meta.get("figure")
        if figure and not Path(figure).suffix and (out_dir / f"{figure}.png").is_file():
            figure = f"{figure}.png"
        if figure:
            parts += [f"![{name}]({figure})", ""]
        parts += [f"`{module.replace('.', '/')}.py` with `configs/experiments/{config}.toml`; "
                  f"{meta['seconds']:.0f} s on {meta['date']} at commit {meta['commit']}.", ""]
        notes = out_dir / f"{name}.notes.md"  # commentary written by hand, kept when the figure is remade
        if notes.is_file():
            parts += [notes.read_text().strip(), ""]
        numbers = meta.get("key_numbers") or {}
        if numbers:
            parts += ["| quantity | value |", "|---|---|"]
            parts += [f"| {k} | {_format(v)} |" for k, v in numbers.items()]
            parts.append("")
    path = out_dir / "README.md"
    with atomic_path(path, force=True) as tmp:
        tmp.write_text("\n".join(parts))
    return path


def run_figures(only: list[str] | None, out_dir: Path, config_dir: Path | None = None) -> int:
    from tqdm import tqdm

    figures = _registry()
    names = list(figures) if not only else only
    unknown = [n for n in names if n not in figures]
    if unknown:
        raise PeeroptError(f"unknown figure(s) {unknown}; choose from {sorted(figures)}")
    from experiments.common import load_config

    from .._io.files import atomic_path

    if config_dir is not None:
        missing = [f"{figures[n][1]}.toml" for n in names if not (config_dir / f"{figures[n][1]}.toml").is_file()]
        if missing:
            raise PeeroptError(f"--configs {config_dir}: no {', '.join(sorted(set(missing)))}")
    out_dir.mkdir(parents=True, exist_ok=True)
    failed = []
    bar = tqdm(names, desc="figures", unit="fig")
    for name in bar:
        module, config, _ = figures[name]
        bar.set_postfix_str(name)
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            tqdm.write(f"{name}: skipped ({module} is not available: {exc.name})")
            continue
        cfg = load_config(config_dir / f"{config}.toml" if config_dir else config)
        t0 = time.perf_counter()
        try:
            result = mod.run(cfg, out_dir) or {}
        except FileNotFoundError as exc:
            tqdm.write(f"{name}: skipped ({exc})")
            continue
        except Exception as exc:  # noqa: BLE001 - report and go on with the other figures
            tqdm.write(f"{name}: FAILED: {type(exc).__name__}: {exc}")
            failed.append(name)
            continue
        meta = {
            "figure": result.get("figure") or cfg.get("output"),
            "key_numbers": result.get("key_numbers", {}),
            "seconds": time.perf_counter() - t0,
            "date": datetime.date.today().isoformat(),
            "commit": _commit(),
        }
        with atomic_path(out_dir / f"{name}.meta.json", force=True) as tmp:
            tmp.write_text(json.dumps(meta, indent=2))
        tqdm.write(f"{name}: {meta['seconds']:.1f} s -> {out_dir / (meta['figure'] or '')}")
    index = write_index(out_dir, figures)
    print(f"index: {index}")
    return 1 if failed else 0


def _cmd(args) -> int:
    from .._io.files import check_writable

    out_dir = Path(args.out) if args.out else REPO / "figures"
    configs = Path(args.configs) if args.configs else None
    if configs is not None and not configs.is_dir():
        raise PeeroptError(f"--configs {configs}: not a directory of experiment configs")
    if out_dir.exists() and not out_dir.is_dir():
        raise PeeroptError(f"--out {out_dir}: exists and is not a directory")
    check_writable(out_dir / "README.md")
    return run_figures(args.only, out_dir, configs)


def register(sub) -> None:
    p = sub.add_parser("figures", help="regenerate the study's figures from configs/experiments",
                       description="Run every experiment (or --only some) and write figures/README.md.")
    p.add_argument("--only", nargs="+", metavar="NAME", help="only these figures")
    p.add_argument("--out", help="output directory (default: figures/ of the checkout)")
    p.add_argument("--configs", help="directory of experiment configs (default: configs/experiments)")
    p.set_defaults(func=_cmd)
