"""Summaries of a run: paper tables (all frames vs keyframes), reason counts, stage timings."""
from __future__ import annotations

from collections import Counter

import numpy as np

from ksapr.metrics import accuracy
from ksapr.posefile import PoseSet
from ksapr.runtime.selector import REASONS, STAGES, FrameResult


def timing_stats(results: list[FrameResult], stages=STAGES, percentiles=(90,)) -> dict:
    """{stage: {"median", "p90", ..., "n"}} over the frames in which the stage ran."""
    out = {}
    for s in stages:
        v = np.array([r.timings[s] for r in results if s in r.timings])
        if len(v) == 0:
            continue
        d = {"median": float(np.median(v)), "n": int(len(v))}
        for p in percentiles:
            d[f"p{p}"] = float(np.percentile(v, p))
        out[s] = d
    return out


def summarize(results: list[FrameResult], gt: PoseSet | None = None) -> dict:
    n = len(results)
    reasons = Counter(r.reason for r in results)
    d = {
        "n_frames": n,
        "keyframe_ratio": (reasons["keyframe"] / n) if n else float("nan"),
        "reasons": {k: reasons.get(k, 0) for k in REASONS},
        "timings_ms": timing_stats(results),
        "all": None,
        "kept": None,
    }
    if gt is not None:
        gi = gt.index()
        scored = [r for r in results if r.t is not None and r.name in gi]
        d["not_scored"] = n - len(scored)  # no valid pose or no ground truth

        def acc(rs):
            if not rs:
                return accuracy(np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 3)), np.zeros((0, 4))).to_dict()
            idx = [gi[r.name] for r in rs]
            return accuracy(np.array([r.t for r in rs]), np.array([r.q for r in rs]), gt.t[idx], gt.q[idx]).to_dict()

        d["all"] = acc(scored)
        d["kept"] = acc([r for r in scored if r.keyframe])
    return d
