"""``ksapr-export model``: an APR checkpoint → canonical, verified, Unity-ready ONNX (+ variants).

Canonical interface: input ``image`` float32 ``[N,3,H,W]`` RGB in [0, 1]; output ``pose`` float32
``[N,7]`` (x, y, z, qw, qx, qy, qz; unit quaternion; camera-to-world); normalisation in-graph;
``metadata_props`` per :mod:`ksapr.runtime.apr`.  Export = TorchScript exporter (``dynamo=False``),
default opset 15 (Sentis documents 7–15); then ``onnx.checker``, onnxruntime-vs-torch parity on
images, the Sentis op lint, optional int8 / fp16 / ORT-format variants, and a summary table.
"""

from __future__ import annotations

import importlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ksapr import __version__
from ksapr.datasets import IMAGE_EXTS, NATIVE_FRAMES
from ksapr.errors import ModelExportError
from ksapr.export.unity_lint import lint_model
from ksapr.io import sha256_file
from ksapr.pose import rotation_error_deg
from ksapr.runtime.apr import META_PREFIX, PreprocessRule
from ksapr.timing import interleaved_ms

IMAGENET = ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225))
DATASETS = ("7scenes", "cambridge")
PARITY_POS_REL = 1e-3  # position error allowed, relative to max(1, |position|)
PARITY_ROT_DEG = 0.1


@dataclass(frozen=True)
class ArchSpec:
    name: str
    output: str  # adapter kind (see ksapr.export.models.adapters.OUTPUT_KINDS)
    normalize: bool  # ImageNet mean/std applied in the wrapper (DFNet normalises inside itself)
    description: str

    def build(self, dataset: str, scene_index: int | None):
        if self.name == "posenet-resnet34":
            from ksapr.export.models.posenet import PoseNetResNet34

            return PoseNetResNet34(), None
        if self.name == "dfnet":
            from ksapr.export.models.dfnet import DFNet

            return DFNet(), None
        if self.name == "ksapr-tiny":
            from ksapr.export.models.tiny import TinyAPR

            return TinyAPR(), None
        from ksapr.export.models.mstransformer import EMSTransPoseNet

        return EMSTransPoseNet(dataset, scene_index), (lambda y: y[0])

    def default_input_size(self, dataset: str) -> tuple[int, int]:
        if self.name == "ksapr-tiny":
            return 96, 128
        if self.name == "dfnet":
            return (240, 320) if dataset == "7scenes" else (240, 427)
        return 224, 224

    def preprocess(self, size: tuple[int, int]) -> PreprocessRule:
        if self.name in ("dfnet", "ksapr-tiny"):
            return PreprocessRule("resize", size)
        return PreprocessRule("resize_short_center_crop", size, short_side=round(max(size) * 256 / 224))

    def check_input_size(self, size: tuple[int, int]):
        h, w = size
        if self.name == "ms-transformer" and size != (224, 224):
            raise ModelExportError(
                "ms-transformer takes 224x224 only (its EfficientNet SAME padding and "
                f"position embeddings are fixed for 224), got {h}x{w}"
            )
        if h < 32 or w < 32 or h > 2048 or w > 2048:
            raise ModelExportError(f"input size {h}x{w} is out of range (32..2048 per side)")


ARCHS = {
    "posenet-resnet34": ArchSpec(
        "posenet-resnet34",
        "position+rotation",
        True,
        "PoseNet, ResNet-34 backbone (youngguncho/PoseNet-Pytorch ResNet)",
    ),
    "dfnet": ArchSpec("dfnet", "matrix3x4", False, "DFNet / DFNet_dm (ActiveVisionLab/DFNet), VGG-16"),
    "ms-transformer": ArchSpec(
        "ms-transformer", "xyzq", True, "EMS-TransPoseNet (yolish/multi-scene-pose-transformer), EfficientNet-B0"
    ),
    "ksapr-tiny": ArchSpec(
        "ksapr-tiny", "xyzq", False, "small CNN APR trained by ksapr-demo (ksapr.export.models.tiny)"
    ),
}


@dataclass
class ExportOptions:
    arch: str
    weights: str  # checkpoint path or "random"
    out: str
    dataset: str = "7scenes"
    input_size: tuple[int, int] | None = None
    opset: int = 15
    quat_convention: str | None = None  # c2w | w2c; default per architecture and dataset
    frame_stats: str | None = None
    scene_index: int | None = None
    quantize: str | None = None  # "int8"
    fp16: bool = False
    ort: bool = False
    output: str | None = None  # custom models: xyzq | matrix3x4 | position+rotation
    preprocess_rule: str = "resize"  # custom models
    pose_frame: str | None = None
    camera_axes: str | None = None
    parity_images: list[str] = field(default_factory=list)
    calibration_images: list[str] = field(default_factory=list)
    threads: int = 2
    seed: int = 0
    latency_runs: int = 20


@dataclass
class VariantRow:
    variant: str
    file: str
    bytes: int
    opset: int
    n_ops: int
    parity_t: float | None  # max abs position error vs torch fp32 (fp32) or vs ONNX fp32 (variants)
    parity_r_deg: float | None
    latency_ms: float | None
    fp32_ms_same_run: float | None  # fp32 latency timed interleaved with this variant
    lint_ok: bool | None  # None: not an ONNX graph (ORT format)
    note: str = ""


@dataclass
class ExportReport:
    arch: str
    dataset: str
    input_size: tuple[int, int]
    rows: list[VariantRow]
    torch_latency_ms: float | None
    lint: dict
    metadata: dict
    mobile_usability: str | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        fp32 = self.rows[0].latency_ms
        d["ort_over_torch"] = (fp32 / self.torch_latency_ms) if fp32 and self.torch_latency_ms else None
        for r in d["rows"]:
            ref = r["fp32_ms_same_run"] or fp32
            r["over_fp32"] = (r["latency_ms"] / ref) if r["latency_ms"] and ref else None
        return d

    def table(self) -> str:
        lines = [
            f"{'variant':<9}{'file':<34}{'size MB':>9}{'opset':>6}{'ops':>6}{'Δt':>10}{'Δr °':>9}"
            f"{'latency ms':>12}{'Sentis':>8}"
        ]
        for r in self.rows:
            pt = "-" if r.parity_t is None else f"{r.parity_t:.1e}"
            pr = "-" if r.parity_r_deg is None else f"{r.parity_r_deg:.3f}"
            lat = "-" if r.latency_ms is None else f"{r.latency_ms:.1f}"
            lines.append(
                f"{r.variant:<9}{Path(r.file).name[:33]:<34}{r.bytes / 1e6:>9.1f}{r.opset:>6}{r.n_ops:>6}"
                f"{pt:>10}{pr:>9}{lat:>12}{'-' if r.lint_ok is None else 'ok' if r.lint_ok else 'NO':>8}"
                + (f"  {r.note}" if r.note else "")
            )
        if self.torch_latency_ms:
            lines.append(
                f"torch eager: {self.torch_latency_ms:.1f} ms → ORT fp32 ÷ torch = "
                f"{self.rows[0].latency_ms / self.torch_latency_ms:.2f} (timed interleaved)"
            )
        for r in self.rows[1:]:
            if r.latency_ms and r.fp32_ms_same_run:
                lines.append(
                    f"{r.variant} ÷ fp32 latency = {r.latency_ms / r.fp32_ms_same_run:.2f} (timed interleaved)"
                )
        return "\n".join(lines)


# -- checkpoints -------------------------------------------------------------------------------
def load_checkpoint(path: str) -> dict:
    """A plain state dict, or one nested under state_dict / model_state_dict / model; a
    ``module.`` (DataParallel) prefix is stripped."""
    import torch

    p = Path(path)
    if not p.is_file():
        raise ModelExportError(f"{p}: no such checkpoint file")
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle errors of many kinds
        raise ModelExportError(
            f"{p}: cannot load as a torch checkpoint ({type(e).__name__}: {str(e)[:200]}); "
            "save a plain state_dict with torch.save(model.state_dict(), path)"
        ) from None
    for key in ("state_dict", "model_state_dict", "model"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
            break
    if not isinstance(obj, dict) or not all(hasattr(v, "shape") for v in obj.values()):
        raise ModelExportError(f"{p}: does not contain a state dict of tensors")
    if obj and all(k.startswith("module.") for k in obj):
        obj = {k[len("module.") :]: v for k, v in obj.items()}
    return obj


def load_weights(net, state: dict, source: str) -> None:
    own = net.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [
        f"{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}"
        for k in own
        if k in state and tuple(state[k].shape) != tuple(own[k].shape)
    ]
    if missing or unexpected or shapes:
        parts = []
        for label, items in (("missing", missing), ("unexpected", unexpected), ("shape mismatch", shapes)):
            if items:
                parts.append(f"{len(items)} {label}: " + ", ".join(items[:8]) + (" …" if len(items) > 8 else ""))
        raise ModelExportError(f"{source}: checkpoint does not fit the architecture — " + "; ".join(parts))
    net.load_state_dict(state, strict=True)


def _custom_factory(spec: str):
    mod, _, fn = spec.partition(":")
    try:
        factory = getattr(importlib.import_module(mod), fn)
    except (ImportError, AttributeError) as e:
        raise ModelExportError(f"cannot import custom model factory {spec!r} ({e})") from None
    return factory


# -- images for parity / calibration -------------------------------------------------------------
def synthetic_images(n: int, seed: int = 0) -> list[np.ndarray]:
    """Textured BGR test images (shapes + noise), for parity checks when no photos are given."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        img = (rng.random((480, 640, 3)) * 80 + 80).astype(np.uint8)
        for _ in range(60):
            c = tuple(int(v) for v in rng.integers(0, 255, 3))
            x, y = (int(v) for v in rng.integers(0, 640, 2))
            cv2.circle(img, (x, y % 480), int(rng.integers(4, 60)), c, -1)
        out.append(cv2.GaussianBlur(img, (3, 3), 0))
    return out


def _read_images(paths: list[str], limit: int) -> list[np.ndarray]:
    imgs = []
    for p in paths[:limit]:
        im = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if im is None:
            raise ModelExportError(f"{p}: cannot read image")
        imgs.append(im)
    return imgs


def image_files(folder: str | None) -> list[str]:
    if not folder:
        return []
    d = Path(folder)
    if not d.is_dir():
        raise ModelExportError(f"{d}: image folder does not exist")
    return sorted(str(p) for p in d.rglob("*") if p.suffix.lower() in IMAGE_EXTS)


# -- helpers -------------------------------------------------------------------------------------
def _session(path: str, threads: int):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def _deviation(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    dt = float(np.abs(a[:, :3] - b[:, :3]).max())
    dr = float(rotation_error_deg(a[:, 3:].astype(np.float64), b[:, 3:].astype(np.float64)).max())
    return dt, dr


def _n_ops(model) -> int:
    return len(model.graph.node)


# -- main entry ----------------------------------------------------------------------------------
def build_canonical(o: ExportOptions):
    """(torch module in the canonical interface, metadata dict, input size)."""
    import torch

    from ksapr.export.models.adapters import CanonicalPose

    if o.dataset not in DATASETS:
        raise ModelExportError(f"unknown dataset {o.dataset!r}; choose {' or '.join(DATASETS)}")
    custom = ":" in o.arch
    if not custom and o.arch not in ARCHS:
        raise ModelExportError(
            f"unknown architecture {o.arch!r}; known: {', '.join(ARCHS)} "
            "(or a custom 'my.module:factory' with --output)"
        )
    torch.manual_seed(o.seed)
    if custom:
        if o.output is None or o.input_size is None:
            raise ModelExportError(
                "a custom model needs --output (xyzq|matrix3x4|position+rotation) and --input-size H W"
            )
        net, select, output, normalize = _custom_factory(o.arch)(), None, o.output, False
        size = tuple(o.input_size)
        if size[0] < 8 or size[1] < 8:
            raise ModelExportError(f"input size {size} is too small")
        rule = PreprocessRule(
            o.preprocess_rule, size, short_side=round(max(size) * 256 / 224) if o.preprocess_rule != "resize" else 0
        )
        arch_desc = f"custom {o.arch}"
    else:
        spec = ARCHS[o.arch]
        size = tuple(o.input_size) if o.input_size else spec.default_input_size(o.dataset)
        spec.check_input_size(size)
        if o.scene_index is not None and spec.name != "ms-transformer":
            raise ModelExportError("--scene-index only applies to ms-transformer")
        n_scenes = {"7scenes": 7, "cambridge": 4}[o.dataset]
        if o.scene_index is not None and not 0 <= o.scene_index < n_scenes:
            raise ModelExportError(f"--scene-index must be in 0..{n_scenes - 1} for {o.dataset}")
        net, select = spec.build(o.dataset, o.scene_index)
        output, normalize, rule, arch_desc = spec.output, spec.normalize, spec.preprocess(size), spec.description
    if o.weights != "random":
        load_weights(net, load_checkpoint(o.weights), o.weights)
    if o.frame_stats and output != "matrix3x4":
        raise ModelExportError("--frame-stats applies to matrix outputs (dfnet)")
    stats = None
    if o.frame_stats:
        try:
            stats = np.loadtxt(o.frame_stats, dtype=np.float64)
        except (OSError, ValueError) as e:
            raise ModelExportError(f"{o.frame_stats}: cannot read pose_avg_stats ({e})") from None
        if stats.shape not in ((3, 4), (4, 4)) or not np.all(np.isfinite(stats)):
            raise ModelExportError(f"{o.frame_stats}: expected a 3x4 or 4x4 matrix, got shape {stats.shape}")
    qc = o.quat_convention or (
        "w2c" if (o.dataset == "cambridge" and o.arch in ("posenet-resnet34", "ms-transformer")) else "c2w"
    )
    if qc not in ("c2w", "w2c"):
        raise ModelExportError(f"--quat-convention must be c2w or w2c, got {qc!r}")
    mean, std = IMAGENET if normalize else (None, None)
    model = CanonicalPose(net, output, mean, std, quat_w2c=qc == "w2c", frame_stats=stats, select=select).eval()
    if output == "matrix3x4" and stats is None and not custom:
        frame, axes = "dfnet label frame (M·A⁻¹·P·M; pass --frame-stats for dataset poses)", "opengl"
    else:
        frame, axes = NATIVE_FRAMES.get(o.dataset, ""), "opencv"
    meta = {
        "architecture": o.arch,
        "description": arch_desc,
        "dataset": o.dataset,
        "input_size": json.dumps(list(size)),
        "preprocess": rule.to_json(),
        "mean": json.dumps(list(IMAGENET[0]) if normalize or o.arch == "dfnet" else None),
        "std": json.dumps(list(IMAGENET[1]) if normalize or o.arch == "dfnet" else None),
        "normalization": "in-graph",
        "color_order": "RGB",
        "input_range": "[0, 1]",
        "pose_frame": o.pose_frame or frame,
        "camera_axes": o.camera_axes or axes,
        "quat_convention": "c2w" if qc == "c2w" else "c2w (network predicts w2c; conjugated in-graph)",
        "output": "pose [N,7]: x y z qw qx qy qz, unit quaternion, camera-to-world",
        "version": __version__,
        "checkpoint_sha256": "random" if o.weights == "random" else sha256_file(o.weights),
        "weights_seed": str(o.seed) if o.weights == "random" else "",
    }
    return model, meta, size, rule


def export_model(o: ExportOptions, progress=print) -> ExportReport:
    import onnx
    import torch

    model, meta, size, rule = build_canonical(o)
    out = Path(o.out)
    if o.opset < 11 or o.opset > 21:
        raise ModelExportError(f"--opset {o.opset} is not supported here (11..21; Sentis documents 7..15)")
    parity_imgs = _read_images(o.parity_images, 8) if o.parity_images else synthetic_images(4, o.seed)
    x = np.concatenate([rule.apply(im) for im in parity_imgs])
    with tempfile.TemporaryDirectory(prefix=".ksapr-export-", dir=out.parent if out.parent.exists() else None) as tmp:
        fp32 = os.path.join(tmp, out.name)
        progress(f"exporting {o.arch} ({size[0]}x{size[1]}, opset {o.opset}) …")
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            try:
                torch.onnx.export(
                    model,
                    (torch.from_numpy(x[:1]),),
                    fp32,
                    input_names=["image"],
                    output_names=["pose"],
                    dynamic_axes={"image": {0: "N"}, "pose": {0: "N"}},
                    opset_version=o.opset,
                    do_constant_folding=True,
                    dynamo=False,
                )
            except Exception as e:
                raise ModelExportError(
                    f"ONNX export failed: {type(e).__name__}: {str(e).splitlines()[0][:300]}"
                ) from None
        m = onnx.load(fp32)
        for k, v in meta.items():
            e = m.metadata_props.add()
            e.key, e.value = META_PREFIX + k, v
        m.producer_name, m.producer_version = "ksapr", __version__
        onnx.save(m, fp32)
        try:
            onnx.checker.check_model(fp32, full_check=True)
        except Exception as e:
            raise ModelExportError(f"onnx.checker rejected the export: {str(e)[:300]}") from None
        lint = lint_model(m)
        # Parity: onnxruntime vs torch on the same preprocessed images.
        with torch.no_grad():
            ref = model(torch.from_numpy(x)).numpy()
        sess = _session(fp32, o.threads)
        got = sess.run(["pose"], {"image": x})[0]
        dt, dr = _deviation(got, ref)
        scale = max(1.0, float(np.abs(ref[:, :3]).max()))
        if not np.all(np.isfinite(got)) or dt > PARITY_POS_REL * scale or dr > PARITY_ROT_DEG:
            raise ModelExportError(
                f"onnxruntime disagrees with torch: position {dt:.3g} (allowed "
                f"{PARITY_POS_REL * scale:.3g}), rotation {dr:.3g}° (allowed {PARITY_ROT_DEG}°)"
            )
        one = x[:1]
        torch.set_num_threads(o.threads)
        with torch.no_grad():
            t_one = torch.from_numpy(one)
            ms = interleaved_ms(
                {"ort": lambda: sess.run(["pose"], {"image": one}), "torch": lambda: model(t_one)}, o.latency_runs
            )
        lat, tlat = ms["ort"], ms["torch"]
        rows = [
            VariantRow(
                "fp32",
                str(out),
                os.path.getsize(fp32),
                lint.opset,
                _n_ops(m),
                dt,
                dr,
                lat,
                lat,
                lint.ok,
                "" if lint.ok else "; ".join(lint.problems),
            )
        ]
        files = {fp32: out}
        if o.quantize:
            if o.quantize != "int8":
                raise ModelExportError(f"--quantize {o.quantize!r}: only int8 is supported")
            calib = _read_images(o.calibration_images, 32) if o.calibration_images else None
            q = os.path.join(tmp, out.stem + ".int8.onnx")
            note = _quantize_int8(fp32, q, rule, calib, tmp)
            rows.append(_variant_row("int8", q, out.with_name(out.stem + ".int8.onnx"), x, got, o, note, sess))
            files[q] = out.with_name(out.stem + ".int8.onnx")
        if o.fp16:
            from onnxruntime.transformers.float16 import convert_float_to_float16

            h = os.path.join(tmp, out.stem + ".fp16.onnx")
            onnx.save(convert_float_to_float16(onnx.load(fp32), keep_io_types=True), h)
            rows.append(
                _variant_row(
                    "fp16",
                    h,
                    out.with_name(out.stem + ".fp16.onnx"),
                    x,
                    got,
                    o,
                    "CPU has few fp16 kernels; meant for GPU/NPU",
                    sess,
                )
            )
            files[h] = out.with_name(out.stem + ".fp16.onnx")
        usability = None
        if o.ort:
            ort_path, usability = _to_ort_format(fp32, tmp)
            r = _variant_row(
                "ort", ort_path, out.with_suffix(".ort"), x, got, o, "ORT format (onnxruntime-mobile)", sess
            )
            r.opset, r.n_ops = lint.opset, rows[0].n_ops
            rows.append(r)
            files[ort_path] = out.with_suffix(".ort")
        out.parent.mkdir(parents=True, exist_ok=True)
        for src, dst in files.items():  # everything verified: move into place (atomic per file)
            os.replace(src, dst)
    return ExportReport(o.arch, o.dataset, size, rows, tlat, lint.to_dict(), meta, usability)


def _variant_row(name, path, final, x, ref, o, note, fp32_sess) -> VariantRow:
    import onnx

    sess = _session(path, o.threads)
    got = sess.run(["pose"], {"image": x})[0]
    dt, dr = _deviation(got, ref)
    one = x[:1]
    ms = interleaved_ms(
        {"v": lambda: sess.run(["pose"], {"image": one}), "fp32": lambda: fp32_sess.run(["pose"], {"image": one})},
        o.latency_runs,
    )
    lat = ms["v"]
    if path.endswith(".ort"):
        return VariantRow(name, str(final), os.path.getsize(path), 0, 0, dt, dr, lat, ms["fp32"], None, note)
    m = onnx.load(path)
    lint = lint_model(m)
    return VariantRow(
        name,
        str(final),
        os.path.getsize(path),
        lint.opset,
        _n_ops(m),
        dt,
        dr,
        lat,
        ms["fp32"],
        lint.ok,
        note + ("" if lint.ok else ("; " if note else "") + "not for Sentis: " + "; ".join(lint.problems)),
    )


def _quantize_int8(src: str, dst: str, rule: PreprocessRule, calib: list | None, tmp: str) -> str:
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quantize_dynamic,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    pre = os.path.join(tmp, "pre.onnx")
    try:
        quant_pre_process(src, pre, skip_symbolic_shape=True)
    except Exception:
        shutil.copy(src, pre)
    if calib:

        class Reader(CalibrationDataReader):
            def __init__(self):
                self.it = iter([{"image": rule.apply(im)} for im in calib])

            def get_next(self):
                return next(self.it, None)

        quantize_static(
            pre,
            dst,
            Reader(),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
        )
        return f"static QDQ, {len(calib)} calibration images"
    quantize_dynamic(pre, dst, weight_type=QuantType.QInt8)
    return "dynamic (no calibration images)"


def _to_ort_format(src: str, tmp: str) -> tuple[str, str]:
    d = os.path.join(tmp, "ort")
    os.makedirs(d, exist_ok=True)
    r = subprocess.run(
        [sys.executable, "-m", "onnxruntime.tools.convert_onnx_models_to_ort", src, "--output_dir", d],
        capture_output=True,
        text=True,
    )
    outs = [p for p in Path(d).glob("*.ort")]
    if r.returncode != 0 or not outs:
        raise ModelExportError(f"ORT-format conversion failed: {(r.stderr or r.stdout).strip().splitlines()[-1:]}")
    u = subprocess.run(
        [sys.executable, "-m", "onnxruntime.tools.check_onnx_model_mobile_usability", src],
        capture_output=True,
        text=True,
    )
    text = (u.stdout + u.stderr).strip().splitlines()
    verdict = next(
        (ln.split("INFO:")[-1].strip() for ln in reversed(text) if "recommend" in ln.lower() or "should" in ln.lower()),
        text[-1] if text else "no verdict",
    )
    return str(outs[0]), verdict
