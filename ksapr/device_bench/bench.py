"""Per-stage CPU profile of the runtime, reported next to the paper's iPhone and PC figures.

Method: modes (APR alone, ``paper``, ``fast``) are interleaved frame by frame so machine drift hits
all of them; figures are medians (p90/p99 and min–max spread kept); thread counts are pinned.
``added latency(mode)`` = median end-to-end latency of the mode − median latency of the APR stage
run alone (decode + preprocess + inference, all threads) on the same frames in the same run.
"""

from __future__ import annotations

import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ksapr import __version__
from ksapr.errors import KsaprError
from ksapr.runtime.apr import OnnxApr
from ksapr.runtime.database import open_database
from ksapr.runtime.features import FeatureExtractor, FeatureOptions
from ksapr.runtime.matching import BFMatcher, GemmMatcher, fused_kernel_status
from ksapr.runtime.retrieval import PoseRetriever
from ksapr.runtime.selector import STAGES, KeyframeSelector, SelectorOptions
from ksapr.runtime.summary import stats, timing_stats
from ksapr.timing import interleaved_ms

#: The paper's figures (ms).  PC: SIFT 8–10, match 1–2, retrieval 1–2 (1 220 images).  iPhone 14 Pro
#: Max, Unity + OpenCVforUnity, PoseNet-ResNet34 in ONNX: APR 39.5, SIFT 36, match 4, retrieval < 1.
PAPER = {
    "pc": {"apr": None, "retrieve": "1–2", "query_features": "8–10", "match": "1–2"},
    "iphone14promax": {"apr": "39.5", "retrieve": "< 1", "query_features": "36", "match": "4"},
}


@dataclass
class BenchOptions:
    db: str
    model: str | None = None
    pred: str | None = None
    image_root: str | None = None
    frames: int = 30
    warmup: int = 3
    threads: int = 2
    modes: tuple[str, ...] = ("paper", "fast")
    sweep: bool = False
    progress: bool = True
    thread_splits: dict | None = None  # mode → (ort, cv) override


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def gemm_peak_gflops(threads: int, n: int = 1024, repeat: int = 7) -> float:
    """float32 GEMM throughput of numpy's BLAS on this CPU (best of ``repeat``)."""
    a = np.random.default_rng(0).random((n, n), dtype=np.float32)
    b = a.T.copy()
    a @ b
    best = min(_time(lambda: a @ b) for _ in range(repeat))
    return 2.0 * n**3 / best / 1e9


def _time(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _frames(o: BenchOptions, db):
    """[(name, path or None, loader)] where loader() → BGR image (or None)."""
    if o.pred:
        from ksapr.posefile import read_poses

        names = read_poses(o.pred).names
    else:
        names = list(db.names)
    if o.image_root:
        root = Path(o.image_root)
        return [(n, root / n, (lambda p=root / n: cv2.imread(str(p), cv2.IMREAD_COLOR))) for n in names]
    idx = {n: i for i, n in enumerate(db.names)}
    missing = [n for n in names if n not in idx]
    if missing:
        raise KsaprError(
            f"without --image-root the queries are the database's stored images, but "
            f"{len(missing)} frame(s) are not in it (e.g. {missing[0]})"
        )
    return [(n, None, (lambda i=idx[n]: cv2.cvtColor(db.image(i), cv2.COLOR_GRAY2BGR))) for n in names]


def run_bench(o: BenchOptions) -> dict:
    if o.model is None and o.pred is None:
        raise KsaprError("give --model and/or --pred")
    db = open_database(o.db)
    frames = _frames(o, db)
    if not frames:
        raise KsaprError("no frames")
    n_total = o.warmup + o.frames
    frames = [frames[i % len(frames)] for i in range(n_total)]
    sels = {}
    for m in o.modes:
        ort_t, cv_t = (o.thread_splits or {}).get(m, (None, None))
        sels[m] = KeyframeSelector(
            SelectorOptions(
                o.db, model=o.model, predictions=o.pred, mode=m, threads=o.threads, ort_threads=ort_t, cv_threads=cv_t
            )
        )
    apr = OnnxApr(o.model, o.threads) if o.model else None
    results = {m: [] for m in o.modes}
    apr_alone = []
    order = (["apr"] if apr else []) + list(o.modes)
    for k, (name, path, load) in enumerate(tqdm(frames, desc="ksapr-bench", unit="frame", disable=not o.progress)):
        rot = order[k % len(order) :] + order[: k % len(order)]  # rotate who goes first
        for m in rot:
            if m == "apr":
                cv2.setNumThreads(o.threads)
                t0 = time.perf_counter()
                img = apr.decode(path) if path is not None else load()
                apr.infer(apr.preprocess(img))
                dt = 1e3 * (time.perf_counter() - t0)
                if k >= o.warmup:
                    apr_alone.append(dt)
                continue
            if path is not None:
                r = sels[m].process_file(path, name)
            else:
                t0 = time.perf_counter()
                img = load()
                r = sels[m].process(img, name, _t0=t0, _decode_ms=1e3 * (time.perf_counter() - t0))
            if k >= o.warmup and r is not None:
                results[m].append(r)
    for s in sels.values():
        s.close()
    out = {"stages": {}, "end_to_end": {}, "reasons": {}, "threads": {}}
    for m, rs in results.items():
        out["stages"][m] = timing_stats(rs, STAGES, (90, 99), spread=True)
        tot = out["stages"][m]["total"]["median"]
        out["end_to_end"][m] = {"median": tot, "fps": 1e3 / tot if tot else None}
        out["reasons"][m] = {r: sum(x.reason == r for x in rs) for r in sorted({x.reason for x in rs})}
        s = sels[m]
        out["threads"][m] = {"ort": s.ort_threads, "cv": s.cv_threads}
    same = None
    if {"paper", "fast"} <= set(results):
        a, b = results["paper"], results["fast"]
        same = float(np.mean([x.keyframe == y.keyframe for x, y in zip(a, b)])) if a else None
    out["decisions_agree"] = same
    if apr_alone:
        out["apr_alone"] = stats(apr_alone, (90, 99), spread=True)
        # Paired per frame (every mode and APR alone ran on every measured frame, back to back in
        # rotating order), so the machine's slow and fast phases cancel in the differences.
        out["added_latency"] = {
            m: float(np.median([r.timings["total"] - t for r, t in zip(rs, apr_alone, strict=True)]))
            for m, rs in results.items()
        }
        if {"paper", "fast"} <= set(results) and out["added_latency"]["paper"] > 0:
            out["added_latency_ratio"] = out["added_latency"]["fast"] / out["added_latency"]["paper"]
    out["matcher"] = matcher_comparison(db, o.threads)
    if o.model:
        out.update(model_section(o.model, o.threads, float(np.median(apr_alone)) if apr_alone else None))
    out["env"] = env_info(o.threads)
    out["paper"] = PAPER
    out["n_frames"] = o.frames
    if o.sweep:
        out["sweep"] = sweeps(db, o.threads)
    db.close()
    return out


def matcher_comparison(db, threads, pairs: int = 20, repeat: int = 5) -> dict:
    """BFMatcher vs GEMM on real descriptor pairs (stored features of random database image pairs),
    timed interleaved; also checks that both count the same good matches.

    ``gemm_ms`` is the GEMM matcher as the runtime uses it: the database image's side (transposed,
    offset, squared norms) prepared once per image and reused, like the stored descriptors
    themselves; ``gemm_cold_ms`` prepares it on every call."""
    if not db.has_features or db.n < 2:
        return {}
    cv2.setNumThreads(threads)
    rng = np.random.default_rng(0)
    bf, gm = BFMatcher(), GemmMatcher(threads)
    ratio = db.params.ratio
    ts: dict = {"bf": [], "gemm": [], "gemm_cold": []}
    agree, sizes = 0, []
    for _ in range(pairs):
        i, j = (int(v) for v in rng.choice(db.n, 2, replace=False))
        a, b = db.features(i)[1], db.features(j)[1]
        sizes.append((len(a), len(b)))
        agree += bf.count(a, b, ratio) == gm.count(a, b, ratio, key=j)
        r = interleaved_ms(
            {
                "bf": lambda: bf.count(a, b, ratio),
                "gemm": lambda: gm.count(a, b, ratio, key=j),
                "gemm_cold": lambda: gm.count(a, b, ratio),
            },
            repeat,
        )
        for k, v in r.items():
            ts[k].append(v)
    mb, mg, mc = (float(np.median(ts[k])) for k in ("bf", "gemm", "gemm_cold"))
    return {
        "bf_ms": mb,
        "gemm_ms": mg,
        "gemm_cold_ms": mc,
        "gemm_over_bf": mg / mb,
        "gemm_cold_over_bf": mc / mb,
        "pairs": pairs,
        "counts_equal": agree / pairs,
        "mean_keypoints": float(np.mean(sizes)),
        "threads": threads,
        "gemm_backend": gm.backend,
    }


def model_section(model: str, threads: int, apr_ms: float | None) -> dict:
    from ksapr.device_bench.flops import count_flops

    d: dict = {"model": {"file": str(model)}}
    flops = count_flops(model)
    sess = OnnxApr(model, threads)
    h, w = sess.info.preprocess.size
    x = np.random.default_rng(0).random((1, 3, h, w), dtype=np.float32)
    variants = {"fp32": model}
    base = Path(model)
    for v in ("int8", "fp16"):
        p = base.with_name(base.stem + f".{v}.onnx")
        if p.is_file():
            variants[v] = str(p)
    sessions = {k: OnnxApr(p, threads) for k, p in variants.items()}
    med = interleaved_ms({k: (lambda s=s: s.infer(x)) for k, s in sessions.items()}, 15)
    d["model"]["variants_ms"] = med
    d["model"]["variants_over_fp32"] = {k: v / med["fp32"] for k, v in med.items()}
    try:
        import torch

        from ksapr.export.onnx_export import ARCHS, ExportOptions, build_canonical

        arch = sess.info.architecture
        if arch in ARCHS:
            import torch

            tm, _, _, _ = build_canonical(
                ExportOptions(arch, "random", "unused.onnx", dataset=sess.info.metadata.get("dataset", "7scenes"))
            )
            torch.set_num_threads(threads)
            xt = torch.from_numpy(x)
            with torch.no_grad():
                ms = interleaved_ms({"torch": lambda: tm(xt), "ort": lambda: sessions["fp32"].infer(x)}, 10)
            d["model"]["torch_eager_ms"] = ms["torch"]
            d["model"]["ort_over_torch"] = ms["ort"] / ms["torch"]
    except ImportError:
        d["model"]["torch_eager_ms"] = None
    d["apr_gflops"] = flops / 1e9 / (med["fp32"] / 1e3)
    d["apr_gflop_count"] = flops / 1e9
    d["gemm_peak_gflops"] = gemm_peak_gflops(threads)
    d["apr_share_of_peak"] = d["apr_gflops"] / d["gemm_peak_gflops"]
    return d


def env_info(threads: int) -> dict:
    import onnxruntime

    return {
        "ksapr": __version__,
        "onnxruntime": onnxruntime.__version__,
        "opencv": cv2.__version__,
        "numpy": np.__version__,
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "threads": threads,
        "python": platform.python_version(),
        "fused_kernel": fused_kernel_status(),
    }


def sweeps(db, threads: int) -> dict:
    cv2.setNumThreads(threads)
    rng = np.random.default_rng(0)
    out = {"retrieval": [], "matching": [], "sift": []}
    for n in (1_000, 10_000, 100_000, 1_000_000):
        side = (n / 1000) ** (1 / 2) * 30  # keep density roughly constant
        p = rng.uniform(0, side, (n, 3)) * [1, 1, 0.1]
        q = rng.normal(size=(n, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        r = PoseRetriever(p, q, 1.0)
        qi = rng.integers(0, n, 2000)
        qt, qq = p[qi] + rng.normal(size=(2000, 3)) * 0.5, q[qi]
        r.query_batch(qt, qq)
        tb = min(_time(lambda: r.query_batch(qt, qq)) for _ in range(3)) / 2000
        ts = min(_time(lambda: [r.query(qt[i], qq[i]) for i in range(300)]) for _ in range(3)) / 300
        out["retrieval"].append({"db_size": n, "batch_us": tb * 1e6, "single_us": ts * 1e6})
    bf, gm = BFMatcher(), GemmMatcher(threads)
    for k in (250, 500, 1000, 2000, 4000):
        a = rng.integers(0, 120, (k, 128)).astype(np.uint8)
        b = rng.integers(0, 120, (k, 128)).astype(np.uint8)
        t_bf = min(_time(lambda: bf.count(a, b, 0.7)) for _ in range(3))
        t_g = min(_time(lambda: gm.count(a, b, 0.7, key=("sweep", k))) for _ in range(3))  # side prepared
        out["matching"].append({"keypoints": k, "bf_ms": t_bf * 1e3, "gemm_ms": t_g * 1e3, "ratio": t_g / t_bf})
    src = cv2.cvtColor(db.image(0), cv2.COLOR_GRAY2BGR) if db.n else np.zeros((380, 380, 3), np.uint8)
    for s in (240, 320, 380, 480):
        ex = FeatureExtractor(FeatureOptions(resize=s, crop=s))
        g = cv2.resize(cv2.cvtColor(src, cv2.COLOR_BGR2GRAY), (s, s), interpolation=cv2.INTER_AREA)
        ex(g)
        t = min(_time(lambda: ex(g)) for _ in range(5))
        out["sift"].append({"size": s, "ms": t * 1e3, "keypoints": len(ex(g)[0])})
    return out
