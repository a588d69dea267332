"""Recording-level bootstrap confidence intervals.

Windows of one recording are correlated, so the resampling unit is the recording: each
bootstrap replicate draws recordings with replacement and pools all of their windows.
Paired comparisons (model vs persistence on the same windows) resample the pairs together,
which is what makes a ratio or a difference CI meaningful.
"""

from __future__ import annotations

import warnings
from typing import Sequence

import numpy as np


def _group_sums(values: np.ndarray, groups: Sequence) -> tuple[np.ndarray, np.ndarray, int]:
    """Per-recording sums [R, ...] and counts [R] of ``values`` [N, ...]."""
    keys, inv = np.unique(np.asarray(groups, dtype=str), return_inverse=True)
    R = len(keys)
    sums = np.zeros((R,) + values.shape[1:])
    np.add.at(sums, inv, values)
    counts = np.bincount(inv, minlength=R).astype(np.float64)
    return sums, counts, R


def _replicates(R: int, n_boot: int, seed: int) -> np.ndarray:
    """Recording multiplicities [n_boot, R] of recordings drawn with replacement."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, R, size=(n_boot, R))
    return np.stack([np.bincount(row, minlength=R) for row in idx]).astype(np.float64)


def _summary(point: float, boots: np.ndarray, alpha: float) -> dict[str, float]:
    lo, hi = np.nanquantile(boots, [alpha / 2, 1 - alpha / 2])
    return {"mean": float(point), "lo": float(lo), "hi": float(hi)}


def bootstrap_mean(values: Sequence[float], groups: Sequence, n_boot: int = 1000, alpha: float = 0.05,
                   seed: int = 0) -> dict[str, float]:
    """Pooled mean of ``values`` [N] with a recording-level (1 - alpha) percentile CI."""
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return {"mean": float("nan"), "lo": float("nan"), "hi": float("nan"), "n": 0, "n_recordings": 0}
    sums, counts, R = _group_sums(v, groups)
    w = _replicates(R, n_boot, seed)  # [n_boot, R]
    boots = (w @ sums) / np.maximum(w @ counts, 1e-12)
    return {**_summary(v.mean(), boots, alpha), "n": int(v.size), "n_recordings": R}


def paired_bootstrap(a: Sequence[float], b: Sequence[float], groups: Sequence, n_boot: int = 1000,
                     alpha: float = 0.05, seed: int = 0) -> dict[str, object]:
    """Means of paired ``a``, ``b`` [N], their difference a - b and ratio mean(a) / mean(b),
    each with a recording-level CI; ``excludes_zero`` / ``excludes_one`` flag the CIs that
    exclude no difference."""
    av, bv = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if av.shape != bv.shape:
        raise ValueError(f"paired_bootstrap: a {av.shape} and b {bv.shape} differ")
    if av.size == 0:
        nan = {"mean": float("nan"), "lo": float("nan"), "hi": float("nan")}
        return {"a": nan, "b": nan, "diff": nan, "ratio": nan, "n": 0, "n_recordings": 0,
                "excludes_zero": False, "excludes_one": False}
    sums, counts, R = _group_sums(np.stack([av, bv], axis=1), groups)  # [R, 2]
    w = _replicates(R, n_boot, seed)
    tot = w @ sums  # [n_boot, 2]
    n = np.maximum(w @ counts, 1e-12)[:, None]
    ma, mb = tot[:, 0:1] / n, tot[:, 1:2] / n
    diff = _summary(av.mean() - bv.mean(), (ma - mb)[:, 0], alpha)
    ratio = _summary(av.mean() / bv.mean() if bv.mean() else float("nan"),
                     (ma / np.where(mb == 0, np.nan, mb))[:, 0], alpha)
    return {"a": _summary(av.mean(), ma[:, 0], alpha), "b": _summary(bv.mean(), mb[:, 0], alpha),
            "diff": diff, "ratio": ratio, "n": int(av.size), "n_recordings": R,
            "excludes_zero": bool(diff["lo"] > 0 or diff["hi"] < 0),
            "excludes_one": bool(ratio["lo"] > 1 or ratio["hi"] < 1)}


def paired_bootstrap_sums(sums_a: Sequence[float], counts_a: Sequence[float], sums_b: Sequence[float],
                          counts_b: Sequence[float], n_boot: int = 1000, alpha: float = 0.05,
                          seed: int = 0) -> dict[str, object]:
    """Like ``paired_bootstrap`` from per-recording sums and counts [R] of two arms scored on
    the same recordings: each replicate draws recordings with replacement and pools both
    arms' sums over the same draw, so a - b and a / b get recording-level CIs."""
    sa, na, sb, nb = (np.asarray(x, np.float64) for x in (sums_a, counts_a, sums_b, counts_b))
    if not (sa.shape == na.shape == sb.shape == nb.shape) or sa.ndim != 1:
        raise ValueError("paired_bootstrap_sums: sums and counts must be equal-length vectors")
    R = sa.size
    if R == 0 or na.sum() == 0 or nb.sum() == 0:
        nan = {"mean": float("nan"), "lo": float("nan"), "hi": float("nan")}
        return {"a": nan, "b": nan, "diff": nan, "ratio": nan, "n_recordings": R,
                "excludes_zero": False, "excludes_one": False}
    w = _replicates(R, n_boot, seed)  # [n_boot, R]
    ma, mb = (w @ sa) / np.maximum(w @ na, 1e-12), (w @ sb) / np.maximum(w @ nb, 1e-12)  # [n_boot]
    pa, pb = sa.sum() / na.sum(), sb.sum() / nb.sum()
    diff = _summary(pa - pb, ma - mb, alpha)
    with warnings.catch_warnings():  # an arm scoring 0 on every draw has no ratio; its NaN CI needs no warning
        warnings.simplefilter("ignore", RuntimeWarning)
        ratio = _summary(pa / pb if pb else float("nan"), ma / np.where(mb == 0, np.nan, mb), alpha)
    return {"a": _summary(pa, ma, alpha), "b": _summary(pb, mb, alpha), "diff": diff, "ratio": ratio,
            "n_recordings": R, "excludes_zero": bool(diff["lo"] > 0 or diff["hi"] < 0),
            "excludes_one": bool(ratio["lo"] > 1 or ratio["hi"] < 1)}
