"""Pack a dataset into a ``.ksdb``: downsample, encode, precompute SIFT, calibrate γ, write atomically."""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ksapr.datasets import Dataset
from ksapr.errors import DatasetError, KsaprError
from ksapr.export.ksdb_writer import DatabaseContent, write_database
from ksapr.runtime.database import decode_stored_image
from ksapr.runtime.features import FeatureExtractor, FeatureOptions, preprocess
from ksapr.runtime.matching import count_good_matches_gemm

ENCODINGS = ("jpeg", "png", "raw")
#: Default JPEG quality (progressive, optimised Huffman tables).  Measured on the 50 fox photos at
#: 380² gray (ratio-test matches to each image's nearest view, summed, vs raw pixels):
#: q86 26 315 B/image −1.8%; q85 25 021 B (24.4 KiB) −2.6%; q84 24 432 B −3.0%; q82 22 719 B −4.3%.
DEFAULT_JPEG_QUALITY = 85


@dataclass(frozen=True)
class PackOptions:
    encoding: str = "jpeg"
    quality: int = DEFAULT_JPEG_QUALITY  # JPEG quality, or PNG compression level 0-9
    features: FeatureOptions | None = field(default_factory=FeatureOptions)  # None: no precomputed features
    image: FeatureOptions = field(default_factory=FeatureOptions)  # resize / crop of stored images
    keypoint_dtype: str = "float32"
    d_th: float = 0.2
    gamma: int | None = 30  # None with calibrate: use the calibrated value
    ratio: float = 0.7
    calibrate: bool = False
    calibration_pairs: int = 200
    seed: int = 0
    workers: int = 1
    progress: bool = True

    def __post_init__(self):
        if self.encoding not in ENCODINGS:
            raise KsaprError(f"unknown encoding {self.encoding!r}; choose one of {', '.join(ENCODINGS)}")
        if self.encoding == "jpeg" and not 1 <= self.quality <= 100:
            raise KsaprError(f"JPEG --quality must be 1..100, got {self.quality}")
        if self.encoding == "png" and not 0 <= self.quality <= 9:
            raise KsaprError(f"PNG --quality is the compression level 0..9, got {self.quality}")
        if not (self.d_th > 0 and 0 < self.ratio <= 1):
            raise KsaprError(f"need d_th > 0 and 0 < ratio <= 1 (got {self.d_th}, {self.ratio})")
        if self.keypoint_dtype not in ("float32", "float16"):
            raise KsaprError(f"keypoint dtype must be float32 or float16, got {self.keypoint_dtype!r}")


@dataclass
class PackSummary:
    path: Path
    n_images: int
    n_missing: int
    file_bytes: int
    image_bytes: int
    feature_bytes: int
    seconds: float
    gamma: int
    calibration: dict | None

    def line(self) -> str:
        n = max(self.n_images, 1)
        s = (
            f"packed {self.n_images} images → {self.path}: {self.file_bytes / 1e6:.2f} MB total, "
            f"images {self.image_bytes / n / 1024:.1f} KiB/image, features {self.feature_bytes / n / 1024:.1f} KiB/image, "
            f"γ {self.gamma}, {self.seconds:.1f} s"
        )
        if self.n_missing:
            s += f"; {self.n_missing} listed image(s) missing, skipped"
        return s


def encode_image(gray: np.ndarray, encoding: str, quality: int) -> bytes:
    if encoding == "raw":
        return gray.tobytes()
    if encoding == "png":
        ok, buf = cv2.imencode(".png", gray, [cv2.IMWRITE_PNG_COMPRESSION, quality])
    else:
        ok, buf = cv2.imencode(
            ".jpg",
            gray,
            [cv2.IMWRITE_JPEG_QUALITY, quality, cv2.IMWRITE_JPEG_OPTIMIZE, 1, cv2.IMWRITE_JPEG_PROGRESSIVE, 1],
        )
    if not ok:
        raise KsaprError(f"OpenCV failed to encode an image as {encoding}")
    return buf.tobytes()


_EXTRACTOR = None


def _process(job):
    """Worker: one image file → (encoded bytes, keypoints, descriptors)."""
    global _EXTRACTOR
    path, opts = job
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"{path}: cannot read image (missing, empty or not an image)")
    gray = preprocess(img, opts.image)
    blob = encode_image(gray, opts.encoding, opts.quality)
    if opts.features is None:
        return blob, None, None
    if _EXTRACTOR is None or _EXTRACTOR.opts != opts.features:
        _EXTRACTOR = FeatureExtractor(opts.features)
    # Features of the image *as stored*, so re-extraction at run time sees identical descriptors.
    kp, desc = _EXTRACTOR(decode_stored_image(blob, opts.encoding, (gray.shape[1], gray.shape[0])))
    return blob, kp, desc


def calibrate_gamma(
    positions: np.ndarray, descriptors: list[np.ndarray], d_th: float, ratio: float, max_pairs: int = 200, seed: int = 0
) -> dict:
    """Paper §3.5: γ = the maximum good-match count between training pairs farther apart than d_th.

    Pairs are drawn at random (seeded) among those farther apart than ``d_th``; at most
    ``max_pairs``.  Returns the suggestion and the distribution's percentiles."""
    n = len(positions)
    rng = np.random.default_rng(seed)
    pairs: set[tuple[int, int]] = set()
    for _ in range(50 * max_pairs):
        if len(pairs) >= max_pairs or n < 2:
            break
        i, j = (int(v) for v in rng.integers(0, n, 2))
        if i != j and np.linalg.norm(positions[i] - positions[j]) > d_th:
            pairs.add((min(i, j), max(i, j)))
    counts = np.array([count_good_matches_gemm(descriptors[i], descriptors[j], ratio) for i, j in sorted(pairs)])
    if len(counts) == 0:
        return {"pairs": 0, "suggested_gamma": None, "note": f"no image pairs farther apart than d_th={d_th}"}
    p = {f"p{k}": float(np.percentile(counts, k)) for k in (50, 90, 99)}
    return {
        "pairs": len(counts),
        "seed": seed,
        "d_th": d_th,
        "ratio": ratio,
        "max": int(counts.max()),
        **p,
        "suggested_gamma": int(counts.max()),
    }


def pack_dataset(ds: Dataset, out: str | os.PathLike, opts: PackOptions) -> PackSummary:
    t0 = time.perf_counter()
    jobs = [(p, opts) for p in ds.paths]
    results = []
    bar = tqdm(total=len(jobs), desc="packing", unit="img", disable=not opts.progress, leave=False)
    try:
        if opts.workers > 1:
            with ProcessPoolExecutor(max_workers=opts.workers) as ex:
                for r in ex.map(_process, jobs, chunksize=max(1, len(jobs) // (8 * opts.workers))):
                    results.append(r)
                    bar.update()
        else:
            for j in jobs:
                results.append(_process(j))
                bar.update()
    finally:
        bar.close()
    blobs = [r[0] for r in results]
    feats = None if opts.features is None else [(r[1], r[2]) for r in results]
    calib = None
    gamma = opts.gamma if opts.gamma is not None else 30
    if opts.calibrate:
        if feats is not None:
            descs = [f[1] for f in feats]
        else:
            ex = FeatureExtractor(opts.image)
            size = (opts.image.crop, opts.image.crop)
            descs = [ex(decode_stored_image(b, opts.encoding, size))[1] for b in blobs]
        calib = calibrate_gamma(ds.poses.t, descs, opts.d_th, opts.ratio, opts.calibration_pairs, opts.seed)
        if opts.gamma is None and calib.get("suggested_gamma") is not None:
            gamma = calib["suggested_gamma"]
    fo = opts.features
    content = DatabaseContent(
        names=list(ds.names),
        positions=ds.poses.t,
        rotations=ds.poses.q,
        images=blobs,
        image_size=(opts.image.crop, opts.image.crop),
        encoding=opts.encoding,
        jpeg_quality=opts.quality if opts.encoding == "jpeg" else -1,
        resize=opts.image.resize,
        crop=opts.image.crop,
        d_th=opts.d_th,
        gamma=int(gamma),
        ratio=opts.ratio,
        features=feats,
        feature_detector="" if fo is None else fo.detector,
        feature_params_json="" if fo is None else fo.params_json(),
        max_features=0 if fo is None else fo.max_features,
        keypoint_dtype=opts.keypoint_dtype,
        scene=ds.scene,
        source_layout=ds.layout,
        pose_frame=ds.pose_frame,
        camera_axes=ds.camera_axes,
        pose_note=ds.pose_note,
        calibration_json=json.dumps(calib) if calib else "",
        extra_json=json.dumps({"split": ds.split, "missing_images": len(ds.missing)}),
    )
    size = write_database(out, content)
    kp_item = 4 if opts.keypoint_dtype == "float32" else 2
    fbytes = 0 if feats is None else sum(len(k) * 2 * kp_item + d.size for k, d in feats)
    return PackSummary(
        Path(out),
        len(blobs),
        len(ds.missing),
        size,
        sum(len(b) for b in blobs),
        fbytes,
        time.perf_counter() - t0,
        int(gamma),
        calib,
    )
