"""Thread split of the fast path, chosen per machine and model; speculation that never blocks.

**Split.**  In ``fast`` mode the APR (onnxruntime, ``ort`` intra-op threads) and the query SIFT (OpenCV,
``cv`` threads) can overlap, or run one after the other with every thread each.  Which is faster
depends on the CPU and the model (how well each scales to more threads), so :func:`choose_split`
*measures* every candidate on a synthetic frame at start-up — the APR at the model's input size, SIFT
on a textured 380² image, concurrently for overlap candidates — and keeps the fastest.  The choice is
cached (``~/.cache/ksapr/thread_splits.json``, or ``$KSAPR_CACHE_DIR``) by model hash, CPU, core count,
thread budget and library versions.  Explicit ``ort_threads`` / ``cv_threads`` override it.

**Speculation.**  An overlapped query SIFT starts before the pose is known; when the pose has no
candidate (or is invalid) its result is useless, but OpenCV's SIFT cannot be cancelled.  Each
speculation therefore runs in a thread of its own (:class:`Speculation`); an abandoned one is demoted
to the lowest CPU priority (nice 19, Linux) and left to finish alone, so it only uses CPU that the next
frame leaves idle, and the next frame's speculation gets a fresh thread instead of queueing behind it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import threading
import time
from concurrent.futures import Future
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

CACHE_VERSION = 1


@dataclass
class SplitChoice:
    ort: int
    cv: int
    overlap: bool  # query SIFT concurrently with the APR (else after retrieval, only with a candidate)
    source: str  # "measured", "cache", "explicit", "default"
    candidates_ms: dict = field(default_factory=dict)  # "ort1_cv1_overlap" → measured ms per frame

    def to_dict(self) -> dict:
        return asdict(self)


class Speculation:
    """Runs ``fn(*args)`` in a new daemon thread; :meth:`abandon` demotes a still-running one."""

    def __init__(self, fn, *args):
        self.future: Future = Future()
        self._tid: int | None = None
        self._started = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(fn, args), name="ksapr-sift", daemon=True)
        self._thread.start()
        self._started.wait()

    def _run(self, fn, args):
        self._tid = threading.get_native_id()
        self._started.set()
        if not self.future.set_running_or_notify_cancel():
            return
        try:
            self.future.set_result(fn(*args))
        except BaseException as e:  # delivered to whoever asks for the result
            self.future.set_exception(e)

    def result(self):
        return self.future.result()

    def abandon(self) -> None:
        """The result will not be used: let the thread finish at the lowest priority."""
        if self.future.done() or self._tid is None:
            return
        with contextlib.suppress(AttributeError, OSError, PermissionError):
            os.setpriority(os.PRIO_PROCESS, self._tid, 19)

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)


def _cache_file() -> Path:
    base = os.environ.get("KSAPR_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "ksapr")
    return Path(base) / "thread_splits.json"


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or what :mod:`platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cache_key(model_path, threads: int) -> str:
    import cv2
    import onnxruntime

    from ksapr import __version__

    h = hashlib.sha256()
    with open(model_path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return "|".join([h.hexdigest()[:16], cpu_model(), str(os.cpu_count()), str(threads), __version__,
                     onnxruntime.__version__, cv2.__version__])  # fmt: skip


def candidates(threads: int) -> list[tuple[int, int, bool]]:
    """Overlap splits that do not oversubscribe the budget, and the sequential split (all threads each)."""
    out = [(a, threads - a, True) for a in range(1, threads)] if threads > 1 else [(1, 1, True)]
    out.append((threads, threads, False))
    return out


def _synthetic_gray(size: int = 380) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(0)
    img = (rng.random((size, size)) * 60 + 100).astype(np.uint8)
    for _ in range(300):
        x, y = (int(v) for v in rng.integers(0, size, 2))
        cv2.circle(img, (x, y), int(rng.integers(3, 25)), int(rng.integers(0, 255)), -1)
    return cv2.GaussianBlur(img, (3, 3), 0)


def measure_split(infer, sift, cv_threads: int, overlap: bool, reps: int = 3) -> float:
    """Median ms of one APR inference and one query SIFT, overlapped (SIFT in its own thread) or not."""
    import cv2

    ts = []
    for _ in range(reps + 1):
        cv2.setNumThreads(cv_threads)
        t0 = time.perf_counter()
        if overlap:
            s = Speculation(sift)
            infer()
            s.result()
        else:
            infer()
            sift()
        ts.append(1e3 * (time.perf_counter() - t0))
    return float(np.median(ts[1:]))


def choose_split(
    model_path, threads: int, make_apr, feature_options, use_cache: bool = True
) -> tuple[SplitChoice, object]:
    """(the fastest measured split, the APR session built for it).  ``make_apr(ort_threads)`` builds an
    :class:`~ksapr.runtime.apr.OnnxApr`."""
    from ksapr.runtime.features import FeatureExtractor

    key = cache_key(model_path, threads)
    path = _cache_file()
    cache = {}
    if use_cache:
        with contextlib.suppress(OSError, ValueError):
            cache = json.loads(path.read_text())
            if cache.get("version") != CACHE_VERSION:
                cache = {}
        hit = cache.get("entries", {}).get(key)
        if hit:
            c = SplitChoice(hit["ort"], hit["cv"], hit["overlap"], "cache", hit.get("candidates_ms", {}))
            return c, make_apr(c.ort)
    gray = _synthetic_gray(feature_options.crop)
    ex = FeatureExtractor(feature_options)
    sessions = {}
    results = {}
    for a, b, ov in candidates(threads):
        apr = sessions.get(a) or sessions.setdefault(a, make_apr(a))
        h, w = apr.info.preprocess.size
        x = np.random.default_rng(0).random((1, 3, h, w), dtype=np.float32)
        results[(a, b, ov)] = measure_split(lambda apr=apr, x=x: apr.infer(x), lambda: ex(gray), b, ov)
    best = min(results, key=results.get)
    c = SplitChoice(best[0], best[1], best[2], "measured",
                    {f"ort{a}_cv{b}_{'overlap' if ov else 'sequential'}": v for (a, b, ov), v in results.items()})  # fmt: skip
    if use_cache:
        with contextlib.suppress(OSError):
            from ksapr.io import atomic_write_text

            entries = cache.get("entries", {})
            entries[key] = {"ort": c.ort, "cv": c.cv, "overlap": c.overlap, "candidates_ms": c.candidates_ms}
            atomic_write_text(path, json.dumps({"version": CACHE_VERSION, "entries": entries}, indent=1))
    return c, sessions[c.ort]
