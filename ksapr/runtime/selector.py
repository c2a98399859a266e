"""KeyframeSelector: options → per-frame :class:`FrameResult` with stage timings (MediaPipe-Tasks style).

Stage order, as on the phone: decode → APR (preprocess, inference) → pose-based retrieval →
features (query; retrieved database image) → match + ratio test → keyframe iff good matches ≥ γ.

Two modes, identical decisions:

``paper``  sequential; SIFT on the query and on the retrieved stored image; OpenCV BFMatcher
           ``knnMatch(k=2)`` + ratio test — the path the paper timed.
``fast``   query SIFT runs concurrently with the APR (it does not depend on the pose); database
           descriptors come precomputed from the ``.ksdb``; matching is the exact GEMM matcher;
           no waiting for the query features when retrieval finds nothing.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ksapr.errors import ConventionMismatchError, KsaprError
from ksapr.posefile import PoseSet
from ksapr.runtime.apr import OnnxApr, PoseFileApr
from ksapr.runtime.database import open_database
from ksapr.runtime.features import FeatureExtractor, FeatureOptions, preprocess
from ksapr.runtime.matching import BFMatcher, GemmMatcher
from ksapr.runtime.retrieval import PoseRetriever, RetrievalOptions

STAGES = (
    "decode",
    "apr_preprocess",
    "apr",
    "retrieve",
    "feature_preprocess",
    "query_features",
    "db_features",
    "match",
    "total",
)
REASONS = ("keyframe", "no_candidate", "few_matches", "invalid_pose", "bad_image")
MODES = ("paper", "fast")

#: (onnxruntime intra-op threads, OpenCV threads) for a budget of N threads, per mode.  Measured with
#: benchmarks/bench_runtime.py, every split of 2 cores (see README): in ``fast`` the APR and the query
#: SIFT overlap, so each gets its own share; two APR threads beside SIFT oversubscribe the cores.
THREAD_SPLITS = {
    "paper": lambda n: (n, n),
    "fast": lambda n: (max(1, n - 1), 1) if n > 1 else (1, 1),
}


@dataclass(frozen=True)
class SelectorOptions:
    """What to run.  ``d_th`` / ``gamma`` / ``ratio`` default to the values stored in the database."""

    database: str | os.PathLike
    model: str | os.PathLike | None = None  # exported ONNX APR
    # A pose file of predictions.  Alone: the APR source.  With ``model``: the model still runs
    # (and is timed) on every frame, but these poses drive retrieval (benchmarking an untrained model).
    predictions: str | os.PathLike | PoseSet | None = None
    mode: str = "fast"
    d_th: float | None = None
    gamma: int | None = None
    ratio: float | None = None
    threads: int = 2
    ort_threads: int | None = None  # default from THREAD_SPLITS
    cv_threads: int | None = None
    quat_distance: str = "euclidean"
    allow_convention_mismatch: bool = False

    def __post_init__(self):
        if self.mode not in MODES:
            raise KsaprError(f"unknown mode {self.mode!r}; choose paper or fast")
        if self.model is None and self.predictions is None:
            raise KsaprError("give an APR source: a model (--model) or predictions (--pred)")
        if self.threads < 1:
            raise KsaprError(f"threads must be >= 1, got {self.threads}")


@dataclass
class FrameResult:
    name: str
    keyframe: bool
    reason: str  # one of REASONS
    t: list[float] | None = None  # predicted position (camera-to-world)
    q: list[float] | None = None  # predicted unit quaternion (qw, qx, qy, qz)
    db_index: int = -1
    db_name: str | None = None
    matches: int | None = None
    timings: dict[str, float] = field(default_factory=dict)  # ms; stages that did not run are absent
    error: str | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def _now() -> float:
    return time.perf_counter()


class KeyframeSelector:
    """Runs KS-APR frame by frame.  Use as a context manager, or call :meth:`close`."""

    def __init__(self, options: SelectorOptions):
        self.options = o = options
        self.db = open_database(o.database)
        p = self.db.params
        self.d_th = o.d_th if o.d_th is not None else p.d_th
        self.gamma = o.gamma if o.gamma is not None else p.gamma
        self.ratio = o.ratio if o.ratio is not None else p.ratio
        ort_t, cv_t = THREAD_SPLITS[o.mode](o.threads)
        self.ort_threads = o.ort_threads or ort_t
        self.cv_threads = o.cv_threads or cv_t
        cv2.setNumThreads(self.cv_threads)
        self.retriever = PoseRetriever(
            self.db.positions, self.db.rotations, RetrievalOptions(self.d_th, o.quat_distance)
        )
        h = self.db.header
        self.features = FeatureOptions.from_params(
            h["resize"], h["crop"], h["feature_detector"], h["feature_params_json"]
        )
        self._query_sift = FeatureExtractor(self.features)
        self._db_sift = FeatureExtractor(self.features)
        self.replay = PoseFileApr(o.predictions) if o.predictions is not None else None
        if o.model is not None:
            self.apr = OnnxApr(o.model, self.ort_threads)
            if self.replay is None:
                self._check_conventions()
        else:
            self.apr = self.replay
        self.use_db_features = o.mode == "fast" and self.db.has_features
        # The match runs after the APR and the query SIFT are done: it may use the whole budget.
        self.matcher = BFMatcher() if o.mode == "paper" else GemmMatcher(o.threads)
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="ksapr-sift") if o.mode == "fast" else None
        self.matcher.count(np.zeros((2, 128), np.uint8), np.ones((2, 128), np.uint8), 0.7)  # warm-up

    # -- setup ------------------------------------------------------------------------------------
    def _check_conventions(self):
        info, meta = self.apr.info, self.db.metadata
        bad = []
        for key, model_v, db_v in (
            ("pose frame", info.pose_frame, meta["pose_frame"]),
            ("camera axes", info.camera_axes, meta["camera_axes"]),
        ):
            if model_v and db_v and model_v != db_v:
                bad.append(f"{key}: model {model_v!r} vs database {db_v!r}")
        if bad and not self.options.allow_convention_mismatch:
            raise ConventionMismatchError(
                "model and database disagree (" + "; ".join(bad) + "); re-export one of them in the other's "
                "frame, or pass --allow-convention-mismatch if you know they agree"
            )

    # -- per frame --------------------------------------------------------------------------------
    def _query_features(self, src, tm: dict) -> tuple[np.ndarray, np.ndarray]:
        """``src``: the frame (BGR array) or its file, decoded here at full resolution."""
        t0 = _now()
        bgr = src if isinstance(src, np.ndarray) else cv2.imread(str(src), cv2.IMREAD_COLOR)
        if bgr is None:
            raise KsaprError(f"{src}: cannot read image")
        gray = preprocess(bgr, self.features)
        t1 = _now()
        kp, de = self._query_sift(gray)
        tm["feature_preprocess"] = 1e3 * (t1 - t0)
        tm["query_features"] = 1e3 * (_now() - t1)
        return kp, de

    def _predict(self, bgr: np.ndarray, name: str, tm: dict) -> np.ndarray:
        if isinstance(self.apr, PoseFileApr):
            t0 = _now()
            out = self.apr.predict(name)
            tm["apr"] = 1e3 * (_now() - t0)
            return out
        t0 = _now()
        x = self.apr.preprocess(bgr)
        t1 = _now()
        out = self.apr.infer(x)
        tm["apr_preprocess"] = 1e3 * (t1 - t0)
        tm["apr"] = 1e3 * (_now() - t1)
        return out if self.replay is None else self.replay.predict(name)

    def process_file(self, path: str | os.PathLike, name: str | None = None) -> FrameResult:
        """Decode an image file, then :meth:`process`; an unreadable file gives ``bad_image``.

        With an ONNX APR the file is decoded twice, each for its consumer: at a reduced JPEG scale
        for the APR (``decode``; see :func:`ksapr.runtime.apr.decode_for`) and at full resolution
        for SIFT (inside ``feature_preprocess``, exactly the pixels the database was built from).
        In ``fast`` mode the SIFT branch decodes in its own thread, concurrently with the APR."""
        name = name if name is not None else Path(path).name
        t0 = _now()
        onnx = isinstance(self.apr, OnnxApr)
        pending = None
        if onnx and self._pool is not None:
            ftm: dict[str, float] = {}
            pending = (self._pool.submit(self._query_features, str(path), ftm), ftm)
        img = self.apr.decode(path) if onnx else cv2.imread(str(path), cv2.IMREAD_COLOR)
        dt = 1e3 * (_now() - t0)
        if img is None:
            return FrameResult(
                name,
                False,
                "bad_image",
                timings={"decode": dt, "total": dt},
                error=f"{path}: cannot read image (missing, empty or not an image)",
            )
        return self.process(
            img, name, _t0=t0, _decode_ms=dt, _pending=pending, _features_from=str(path) if onnx else None
        )

    def process(
        self,
        image: np.ndarray,
        name: str,
        _t0: float | None = None,
        _decode_ms: float | None = None,
        _pending=None,
        _features_from=None,
    ) -> FrameResult:
        """One frame (uint8 BGR or gray image).  Never raises on bad frame data."""
        t0 = _t0 if _t0 is not None else _now()
        if cv2.getNumThreads() != self.cv_threads:
            cv2.setNumThreads(self.cv_threads)  # process-global; selectors with other splits may share it
        tm: dict[str, float] = {}
        if _decode_ms is not None:
            tm["decode"] = _decode_ms
        try:
            r = self._run(image, name, tm, _pending, _features_from)
        except Exception as e:  # one bad frame must not stop the loop
            r = FrameResult(name, False, "bad_image", error=f"{type(e).__name__}: {e}")
        r.timings = tm
        tm["total"] = 1e3 * (_now() - t0)
        return r

    def _run(self, image: np.ndarray, name: str, tm: dict, pending=None, features_from=None) -> FrameResult:
        if (
            not isinstance(image, np.ndarray)
            or image.dtype != np.uint8
            or image.ndim not in (2, 3)
            or image.shape[0] < 8
            or image.shape[1] < 8
        ):
            desc = getattr(image, "shape", type(image).__name__)
            return FrameResult(name, False, "bad_image", error=f"expected a uint8 image, got {desc}")
        if pending is not None:
            fut, ftm = pending
        elif self._pool is not None and not isinstance(self.apr, PoseFileApr):
            ftm = {}  # filled by the SIFT thread
            fut = self._pool.submit(self._query_features, image, ftm)
        else:  # paper mode, or a pose file: the pose is there at once, no APR to overlap with
            fut = None
        out = np.asarray(self._predict(image, name, tm), dtype=np.float64).reshape(-1)
        if out.shape != (7,) or not np.all(np.isfinite(out)) or np.linalg.norm(out[3:]) < 1e-12:
            return FrameResult(name, False, "invalid_pose", error=f"APR output {out.tolist()[:7]} is not a valid pose")
        t, q = out[:3], out[3:] / np.linalg.norm(out[3:])
        res = FrameResult(name, False, "no_candidate", t.tolist(), q.tolist())
        t1 = _now()
        j = self.retriever.query(t, q)
        tm["retrieve"] = 1e3 * (_now() - t1)
        if j < 0:
            return res  # early exit: nothing to verify against
        res.db_index, res.db_name = j, self.db.names[j]
        if fut is not None:
            db_desc = self._db_descriptors(j, tm)
            _kp, q_desc = fut.result()  # the SIFT thread decoded the same file: same pixels
            tm.update(ftm)
        else:
            _kp, q_desc = self._query_features(image if features_from is None else features_from, tm)
            db_desc = self._db_descriptors(j, tm)
        t2 = _now()
        res.matches = self.matcher.count(q_desc, db_desc, self.ratio, key=j)  # key: reuse the DB side
        tm["match"] = 1e3 * (_now() - t2)
        res.keyframe = res.matches >= self.gamma
        res.reason = "keyframe" if res.keyframe else "few_matches"
        return res

    def _db_descriptors(self, j: int, tm: dict) -> np.ndarray:
        t0 = _now()
        if self.use_db_features:
            de = self.db.features(j)[1]
        else:
            de = self._db_sift(self.db.image(j))[1]
        tm["db_features"] = 1e3 * (_now() - t0)
        return de

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(wait=True)
        self.db.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
