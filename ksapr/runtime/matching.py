"""Match stage: nearest-two search + Lowe's ratio test, counted as "good matches".

Two matchers with identical results on SIFT's uint8-valued descriptors:

* :class:`BFMatcher` — OpenCV ``BFMatcher(NORM_L2).knnMatch(k=2)``, the paper's path;
* :class:`GemmMatcher` — squared distances ‖a‖² + ‖b‖² − 2a·b from **one matrix product**, then the
  two smallest per query row.  Descriptor values are integers 0–255 in 128 dimensions, so every
  product and partial sum is an integer below 2²⁴: the distances are exact and equal BFMatcher's
  bit for bit (the final sqrt is correctly rounded in float32 in both).  The default backend runs
  the product as onnxruntime's integer GEMM (``MatMulInteger``, MLAS) followed by ``TopK`` in one
  small graph; ``backend="numpy"`` uses a float32 BLAS product instead.

The ratio test keeps query descriptor i when d₁ < ratio · d₂ (strict; d₁ ≤ d₂ its two nearest
database distances, compared as BFMatcher's Python caller does: float32 distances promoted to
double); with fewer than two database descriptors nothing passes.
"""
from __future__ import annotations

import threading

import cv2
import numpy as np

from ksapr.errors import KsaprError


def _empty(query, train) -> bool:
    return len(query) == 0 or len(train) < 2


def _ratio(best_sq, second_sq, ratio: float) -> np.ndarray:
    b = np.sqrt(np.asarray(best_sq, dtype=np.float32)).astype(np.float64)
    s = np.sqrt(np.asarray(second_sq, dtype=np.float32)).astype(np.float64)
    return b < ratio * s


class BFMatcher:
    """OpenCV brute force, ``knnMatch(k=2)`` — the path the paper timed."""

    name = "bf"

    def __init__(self):
        self._bf = cv2.BFMatcher(cv2.NORM_L2)

    def mask(self, query: np.ndarray, train: np.ndarray, ratio: float) -> np.ndarray:
        out = np.zeros(len(query), dtype=bool)
        if _empty(query, train):
            return out
        q = np.ascontiguousarray(query, dtype=np.float32)
        t = np.ascontiguousarray(train, dtype=np.float32)
        for pair in self._bf.knnMatch(q, t, k=2):
            if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
                out[pair[0].queryIdx] = True
        return out

    def count(self, query, train, ratio: float, key=None) -> int:
        return int(self.mask(query, train, ratio).sum())


def _nearest_two_graph():
    from onnx import TensorProto as TP
    from onnx import helper

    # B enters as int8 (b − 128) with zero point −128, so MLAS takes its fast u8×s8 kernels; the
    # product is still the exact integer a·b.
    nodes = [
        helper.make_node("MatMulInteger", ["a", "bt", "", "bzp"], ["ab"]),  # int32, exact
        helper.make_node("Add", ["ab", "ab"], ["ab2"]),
        helper.make_node("Sub", ["ab2", "bb"], ["score"]),  # 2a·b − ‖b‖² = ‖a‖² − d²
        helper.make_node("Constant", [], ["k"], value=helper.make_tensor("kv", TP.INT64, [1], [2])),
        helper.make_node("TopK", ["score", "k"], ["top", "idx"], axis=1, largest=1, sorted=1),
    ]
    g = helper.make_graph(
        nodes, "ksapr_nearest_two",
        [helper.make_tensor_value_info("a", TP.UINT8, ["N", "D"]),
         helper.make_tensor_value_info("bt", TP.INT8, ["D", "M"]),
         helper.make_tensor_value_info("bb", TP.INT32, [1, "M"])],
        [helper.make_tensor_value_info("top", TP.INT32, ["N", 2]),
         helper.make_tensor_value_info("idx", TP.INT64, ["N", 2])],
        [helper.make_tensor("bzp", TP.INT8, [], [-128])],
    )
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)]).SerializeToString()


class GemmMatcher:
    """Nearest-two search by one matrix product (see module docstring)."""

    name = "gemm"

    def __init__(self, threads: int | None = None, backend: str = "ort"):
        if backend not in ("ort", "numpy"):
            raise KsaprError(f"GEMM matcher backend must be 'ort' or 'numpy', got {backend!r}")
        self.backend = backend
        self.threads = threads
        self._sess = None
        self._lock = threading.Lock()
        self._prepared: dict = {}  # key → (bt, bb) of a train set seen before (e.g. a database image)

    def _session(self):
        if self._sess is None:
            import onnxruntime as ort

            so = ort.SessionOptions()
            so.intra_op_num_threads = self.threads or 0
            so.inter_op_num_threads = 1
            so.log_severity_level = 3
            so.add_session_config_entry("session.intra_op.allow_spinning", "0")  # see ksapr.runtime.apr
            self._sess = ort.InferenceSession(_nearest_two_graph(), so, providers=["CPUExecutionProvider"])
        return self._sess

    def _train_side(self, b: np.ndarray, key):
        """(B as int8 b − 128, transposed; ‖b‖² as int32 [1, M]), cached by ``key`` when given."""
        hit = self._prepared.get(key) if key is not None else None
        if hit is None:
            hit = (np.ascontiguousarray((b.T.astype(np.int16) - 128).astype(np.int8)),
                   np.einsum("ij,ij->i", b.astype(np.int32), b.astype(np.int32))[None, :])
            if key is not None:
                if len(self._prepared) >= 256:
                    self._prepared.clear()
                self._prepared[key] = hit
        return hit

    def nearest_two_sq(self, query: np.ndarray, train: np.ndarray, key=None) -> tuple[np.ndarray, np.ndarray]:
        """Exact smallest and second-smallest squared L2 distances (int64) of each query row.

        ``key`` names a train set that recurs (a database image index): its prepared form is reused."""
        a = np.ascontiguousarray(query, dtype=np.uint8)
        b = np.ascontiguousarray(train, dtype=np.uint8)
        aa = np.einsum("ij,ij->i", a.astype(np.int32), a.astype(np.int32)).astype(np.int64)
        if self.backend == "ort":
            with self._lock:
                bt, bb = self._train_side(b, key)
                top, _ = self._session().run(None, {"a": a, "bt": bt, "bb": bb})
            return aa - top[:, 0], aa - top[:, 1]
        bb = np.einsum("ij,ij->i", b.astype(np.int32), b.astype(np.int32))
        d = (np.float32(-2.0) * (a.astype(np.float32) @ b.astype(np.float32).T)) + bb.astype(np.float32)[None]
        j = np.argmin(d, axis=1)
        rows = np.arange(len(a))
        best = d[rows, j].copy()
        d[rows, j] = np.inf
        return aa + best.astype(np.int64), aa + d.min(axis=1).astype(np.int64)

    def mask(self, query: np.ndarray, train: np.ndarray, ratio: float, key=None) -> np.ndarray:
        if _empty(query, train):
            return np.zeros(len(query), dtype=bool)
        _check_uint8_range(query, train)
        b2, s2 = self.nearest_two_sq(query, train, key)
        return _ratio(b2, s2, ratio)

    def count(self, query, train, ratio: float, key=None) -> int:
        return int(self.mask(query, train, ratio, key).sum())


def _check_uint8_range(*arrays):
    for a in arrays:
        if a.dtype != np.uint8:
            if a.size and (a.min() < 0 or a.max() > 255 or not np.array_equal(np.rint(a), a)):
                raise KsaprError("the GEMM matcher needs integer descriptors in 0..255 (SIFT); use the BF matcher")


_DEFAULT_GEMM = None


def count_good_matches_gemm(query, train, ratio: float) -> int:
    global _DEFAULT_GEMM
    if _DEFAULT_GEMM is None:
        _DEFAULT_GEMM = GemmMatcher()
    return _DEFAULT_GEMM.count(query, train, ratio)

