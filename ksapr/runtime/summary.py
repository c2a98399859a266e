"""Summaries of a run: paper tables (all frames vs keyframes), reason counts, stage timings."""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass

import numpy as np

from ksapr.metrics import accuracy
from ksapr.posefile import PoseSet
from ksapr.runtime.selector import REASONS, STAGES, FrameResult


def stats(values, percentiles=(90,), spread: bool = False) -> dict:
    """{"median", "p<k>"…, "n"} (+ "min", "max" with ``spread``) of a sample; {} when it is empty."""
    v = np.asarray(values, dtype=np.float64)
    if len(v) == 0:
        return {}
    d = {"median": float(np.median(v)), "n": len(v)}
    d.update({f"p{p}": float(np.percentile(v, p)) for p in percentiles})
    if spread:
        d.update(min=float(v.min()), max=float(v.max()))
    return d


def timing_stats(results: list[FrameResult], stages=STAGES, percentiles=(90,), spread: bool = False) -> dict:
    """{stage: stats} over the frames in which the stage ran."""
    out = {s: stats([r.timings[s] for r in results if s in r.timings], percentiles, spread) for s in stages}
    return {s: d for s, d in out.items() if d}


@dataclass
class RunSummary:
    """What a run did: counts per reason, stage timings, and (with ground truth) the paper's table
    for all frames and for the keyframes (:class:`ksapr.metrics.Accuracy` as dicts)."""

    n_frames: int
    keyframe_ratio: float
    reasons: dict[str, int]
    timings_ms: dict[str, dict]
    all: dict | None = None
    kept: dict | None = None
    not_scored: int | None = None  # frames without a valid pose or without ground truth
    mode: str | None = None
    d_th: float | None = None
    gamma: int | None = None
    ratio: float | None = None
    interrupted: bool = False

    def to_dict(self) -> dict:
        d = asdict(self)
        if self.not_scored is None:
            d.pop("not_scored")
        return d


def summarize(results: list[FrameResult], gt: PoseSet | None = None) -> RunSummary:
    n = len(results)
    reasons = Counter(str(r.reason) for r in results)
    s = RunSummary(
        n_frames=n,
        keyframe_ratio=(reasons["keyframe"] / n) if n else float("nan"),
        reasons={k: reasons.get(k, 0) for k in REASONS},
        timings_ms=timing_stats(results),
    )
    if gt is not None:
        gi = gt.index()
        scored = [r for r in results if r.t is not None and r.name in gi]
        s.not_scored = n - len(scored)

        def acc(rs):
            if not rs:
                return accuracy(np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 3)), np.zeros((0, 4))).to_dict()
            idx = [gi[r.name] for r in rs]
            return accuracy(np.array([r.t for r in rs]), np.array([r.q for r in rs]), gt.t[idx], gt.q[idx]).to_dict()

        s.all = acc(scored)
        s.kept = acc([r for r in scored if r.keyframe])
    return s
