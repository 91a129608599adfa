"""Peaks of the sweep curve: local maxima ranked by prominence, the starts of the refinement, and the choice
of one refined peak by a rule (module docstring of `peeropt._autofocus.search`, steps 3 and 5)."""

from __future__ import annotations

import numpy as np

__all__ = ["find_peaks", "peak_starts", "peak_brackets", "choose_peak"]


def find_peaks(scores: np.ndarray) -> list[tuple[int, float]]:
    """Local maxima (index, prominence) of a 1-D curve, most prominent first.

    A plateau counts once (its first index); the ends count when they are higher than their neighbour.
    Prominence: the height above the higher of the two lowest points separating the peak from higher
    ground on either side (the curve's minimum where no higher point exists on that side).
    """
    s = np.asarray(scores, np.float64)
    n = len(s)
    if n == 1:
        return [(0, float(s[0]))]
    out = []
    for i in range(n):
        left = s[i - 1] if i > 0 else -np.inf
        right = s[i + 1] if i < n - 1 else -np.inf
        if s[i] > left and s[i] >= right:
            j = i - 1
            lmin = s[i]
            while j >= 0 and s[j] <= s[i]:
                lmin = min(lmin, s[j])
                j -= 1
            if j < 0:
                lmin = min(lmin, s[: i + 1].min())
            k = i + 1
            rmin = s[i]
            while k < n and s[k] <= s[i]:
                rmin = min(rmin, s[k])
                k += 1
            if k >= n:
                rmin = min(rmin, s[i:].min())
            base = max(lmin if i > 0 else -np.inf, rmin if i < n - 1 else -np.inf)
            if not np.isfinite(base):
                base = s.min()
            out.append((i, float(s[i] - base)))
    out.sort(key=lambda p: -p[1])
    return out


def peak_starts(scores: np.ndarray, k: int) -> list[tuple[int, float]]:
    """The `k` starts (sweep index, prominence) of the refinement: the `k` most prominent peaks of `scores`
    (non-finite scores count as the lowest finite one), repeated in turn when there are fewer, so that the
    vmapped solve always has `k` starts (one compilation)."""
    finite = np.isfinite(scores)
    floor = np.nanmin(scores[finite]) if finite.any() else 0.0
    found = find_peaks(np.where(finite, scores, floor))[: int(k)]
    return [found[i % len(found)] for i in range(int(k))]


def peak_brackets(u: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi): the inverse-distance bracket `[u_(i+1), u_(i-1)]` of each peak index i of the sweep `u`
    (near to far, so lo is the farther neighbour), clipped to the sweep."""
    n = len(u)
    return u[np.clip(index + 1, 0, n - 1)], u[np.clip(index - 1, 0, n - 1)]


def choose_peak(distances, scores, rule: str, ratio: float) -> tuple[int, str]:
    """Index of the chosen peak and the reason, for refined peaks at `distances` with `scores`.

    "best": the highest score; "farthest" / "nearest": the farthest / nearest peak scoring at least `ratio`
    times the best (the best itself when the best score is not positive).
    """
    distances = np.asarray(distances, np.float64)
    scores = np.asarray(scores, np.float64)
    best = int(np.argmax(scores))
    if rule == "best" or len(scores) == 1:
        return best, f"the highest score ({scores[best]:.4g}) of {len(scores)} peak(s)"
    ok = np.flatnonzero(scores >= ratio * scores[best]) if scores[best] > 0 else np.array([best])
    pick = int(ok[np.argmax(distances[ok])]) if rule == "farthest" else int(ok[np.argmin(distances[ok])])
    word = "farthest" if rule == "farthest" else "nearest"
    if pick == best:
        return pick, (f"the {word} of the {len(ok)} peak(s) scoring at least {ratio:g} x the best, and itself "
                      f"the best ({scores[best]:.4g})")
    return pick, (f"the {word} of the {len(ok)} peak(s) scoring at least {ratio:g} x the best ({scores[best]:.4g} "
                  f"at {distances[best]:.3f} m): score {scores[pick]:.4g} at {distances[pick]:.3f} m; nearer peaks "
                  "are taken for occluder layers in front of the target" if rule == "farthest" else
                  f"the {word} of the {len(ok)} peak(s) scoring at least {ratio:g} x the best")
