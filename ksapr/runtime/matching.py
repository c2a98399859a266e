"""Match stage: nearest-two search + Lowe's ratio test, counted as "good matches".

Two matchers with identical results on uint8-valued descriptors:

* :func:`count_good_matches_bf` — OpenCV ``BFMatcher(NORM_L2).knnMatch(k=2)``, the paper's path;
* :func:`count_good_matches_gemm` — squared distances ‖a‖² + ‖b‖² − 2a·b from one float32 matrix
  product, then the two smallest per query row.  With descriptor values that are integers ≤ 255 and
  128 dimensions every product and partial sum is an integer below 2²⁴, so float32 holds them
  exactly and the distances equal BFMatcher's bit for bit (sqrt is correctly rounded in both).

The ratio test keeps query descriptor i when d₁ < ratio · d₂ (strict), d₁ ≤ d₂ its two nearest
database distances; with fewer than two database descriptors nothing passes.
"""
from __future__ import annotations

import cv2
import numpy as np

_BF = None


def _as_f32(d: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(d, dtype=np.float32)


def ratio_mask_bf(query: np.ndarray, train: np.ndarray, ratio: float) -> np.ndarray:
    """Bool mask over query descriptors that pass the ratio test (BFMatcher knnMatch k=2)."""
    global _BF
    out = np.zeros(len(query), dtype=bool)
    if len(query) == 0 or len(train) < 2:
        return out
    if _BF is None:
        _BF = cv2.BFMatcher(cv2.NORM_L2)
    for pair in _BF.knnMatch(_as_f32(query), _as_f32(train), k=2):
        if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
            out[pair[0].queryIdx] = True
    return out


def nearest_two_sq(query: np.ndarray, train: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smallest and second-smallest squared L2 distance from each query row to ``train`` (float32)."""
    q = _as_f32(query)
    t = _as_f32(train)
    d = t.dtype.type(-2.0) * (q @ t.T)
    d += np.einsum("ij,ij->i", t, t)[None, :]
    j = np.argmin(d, axis=1)
    rows = np.arange(len(q))
    best = d[rows, j].copy()
    d[rows, j] = np.inf
    second = d.min(axis=1)
    qq = np.einsum("ij,ij->i", q, q)
    return np.maximum(best + qq, 0), np.maximum(second + qq, 0)


def ratio_mask_gemm(query: np.ndarray, train: np.ndarray, ratio: float) -> np.ndarray:
    if len(query) == 0 or len(train) < 2:
        return np.zeros(len(query), dtype=bool)
    b2, s2 = nearest_two_sq(query, train)
    # Compare as BFMatcher's Python caller does: float32 distances, promoted to double.
    return np.sqrt(b2).astype(np.float64) < ratio * np.sqrt(s2).astype(np.float64)


def count_good_matches_bf(query, train, ratio: float) -> int:
    return int(ratio_mask_bf(query, train, ratio).sum())


def count_good_matches_gemm(query, train, ratio: float) -> int:
    return int(ratio_mask_gemm(query, train, ratio).sum())


MATCHERS = {"bf": count_good_matches_bf, "gemm": count_good_matches_gemm}
