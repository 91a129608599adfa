"""The scenes a variant missed, from a run's JSON: truth, occluder layers, the peaks and the chosen distance.

    python -m experiments.autofocus_eval.failures figures/autofocus_eval.json [--variant default]
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

__all__ = ["failure_lines", "main"]


def failure_lines(data: dict, variant: str) -> list[str]:
    """One line a missed scene, and a count of where the misses landed."""
    lines, where = [], Counter()
    for row in data["scenes"]:
        r = row["results"][variant]
        if r["within_dof"]:
            continue
        where[r["closest"]] += 1
        layers = ", ".join(f"{z:.2f} ({d:.2f})" for z, d in zip(row["layer_distances"], row["layer_densities"]))
        peaks = ", ".join(f"{p:.2f}" for p in r["peaks"])
        dist = "error" if r["distance"] is None else f"{r['distance']:.2f}"
        lines.append(f"#{row['index']:3d} {row['band']:7s} {row['texture']:8s} {row['width']}x{row['height']} "
                     f"N={row['views']:2d} D={row['density']:.2f} target {row['distance_true']:.2f} m "
                     f"({row['target_disparity_px']:.1f} px) | layers {layers} | peaks {peaks} | chose {dist} "
                     f"({r['error_px'] if r['error_px'] is not None else float('inf'):.1f} px, {r['closest']})"
                     f"{' | fixed ' + row['image_fixed'] if row['image_fixed'] else ''}")
    lines.append(f"{sum(where.values())} misses, nearest layer: {dict(where)}")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("json", type=Path)
    ap.add_argument("--variant", default=None)
    args = ap.parse_args(argv)
    data = json.loads(args.json.read_text())
    variant = args.variant or next(iter(data["scenes"][0]["results"]))
    print("\n".join(failure_lines(data, variant)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
