"""``ksapr-export``: ``model`` (checkpoint → ONNX), ``db`` (dataset → .ksdb), ``inspect`` (check a .ksdb)."""

from __future__ import annotations

import argparse
import sys

from ksapr.cli_util import cli_entry, dumps


def _add_db(sub):
    p = sub.add_parser("db", help="pack a dataset's pose-labelled training images into a .ksdb")
    p.add_argument("dataset", help="dataset folder (7-Scenes scene, Cambridge scene, NeRF folder or image root)")
    p.add_argument("--out", required=True, help="output .ksdb file (written atomically)")
    p.add_argument("--layout", default="auto", choices=["auto", "7scenes", "cambridge", "posefile", "nerf"])
    p.add_argument("--split", default="train", choices=["train", "test", "all"])
    p.add_argument("--poses", help="pose file; with --layout posefile the images to pack, else replaces poses by name")
    p.add_argument("--pose-frame", help="override the recorded pose frame (free text)")
    p.add_argument("--camera-axes", choices=["opencv", "opengl"], help="override the recorded camera axes")
    p.add_argument("--encoding", default="jpeg", choices=["jpeg", "png", "raw"])
    p.add_argument("--quality", type=int, help="JPEG quality 1-100 (default 85) or PNG level 0-9 (default 3)")
    p.add_argument("--features", default="sift", choices=["sift", "none"])
    p.add_argument("--max-features", type=int, default=0, help="keep the N strongest keypoints (0 = all)")
    p.add_argument("--keypoints", default="float32", choices=["float32", "float16"], help="keypoint storage dtype")
    p.add_argument("--image-size", type=int, nargs=2, metavar=("RESIZE", "CROP"), default=(384, 380))
    p.add_argument("--dth", type=float, help="d_th (default per layout: 7scenes 0.2, cambridge 1.5)")
    p.add_argument("--gamma", type=int, help="γ (default per layout: 7scenes 30, cambridge 20; --calibrate sets it)")
    p.add_argument("--ratio", type=float, help="Lowe ratio (default 0.7; 0.5 for repetitive scenes)")
    p.add_argument("--calibrate", action="store_true", help="suggest γ from far-apart training pairs (paper §3.5)")
    p.add_argument("--calibration-pairs", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--strict", action="store_true", help="a listed image file that is missing is an error")
    p.add_argument("--allow-missing", action="store_true", help="with --poses: drop images without a pose")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_model(sub):
    p = sub.add_parser("model", help="export an APR checkpoint to canonical ONNX (+ checks and variants)")
    p.add_argument("arch", help="posenet-resnet34 | dfnet | ms-transformer | my.module:factory")
    p.add_argument("--weights", required=True, help="checkpoint (.pth/.pt) or 'random' (seeded, untrained)")
    p.add_argument("--out", required=True, help="output .onnx (variants are written beside it)")
    p.add_argument("--dataset", default="7scenes", choices=["7scenes", "cambridge"])
    p.add_argument("--input-size", type=int, nargs=2, metavar=("H", "W"))
    p.add_argument("--opset", type=int, default=15)
    p.add_argument(
        "--quat-convention",
        choices=["c2w", "w2c"],
        help="what the network predicts (default: w2c for PoseNet/MS-T on Cambridge, else c2w)",
    )
    p.add_argument("--frame-stats", help="DFNet: pose_avg_stats.txt, to output dataset poses")
    p.add_argument("--scene-index", type=int, help="MS-Transformer: fixed scene (default: argmax)")
    p.add_argument("--output", choices=["xyzq", "matrix3x4", "position+rotation"], help="custom models")
    p.add_argument(
        "--preprocess",
        default="resize",
        choices=["resize", "resize_short_center_crop"],
        help="custom models: resize rule recorded in the metadata",
    )
    p.add_argument("--pose-frame", help="override the recorded pose frame")
    p.add_argument("--camera-axes", choices=["opencv", "opengl"], help="override the recorded camera axes")
    p.add_argument("--quantize", choices=["int8"])
    p.add_argument("--fp16", action="store_true")
    p.add_argument("--ort", action="store_true", help="also write the ORT-format model and check mobile usability")
    p.add_argument("--calibration-images", help="folder of images for static int8 calibration")
    p.add_argument("--parity-images", help="folder of images for the onnxruntime-vs-torch check")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")


def run_model(a) -> int:
    from ksapr.export.onnx_export import ExportOptions, export_model, image_files

    o = ExportOptions(
        arch=a.arch,
        weights=a.weights,
        out=a.out,
        dataset=a.dataset,
        input_size=tuple(a.input_size) if a.input_size else None,
        opset=a.opset,
        quat_convention=a.quat_convention,
        frame_stats=a.frame_stats,
        scene_index=a.scene_index,
        quantize=a.quantize,
        fp16=a.fp16,
        ort=a.ort,
        output=a.output,
        preprocess_rule=a.preprocess,
        pose_frame=a.pose_frame,
        camera_axes=a.camera_axes,
        parity_images=image_files(a.parity_images)[:8],
        calibration_images=image_files(a.calibration_images)[:32],
        threads=a.threads,
        seed=a.seed,
    )
    rep = export_model(o, progress=(lambda s: None) if a.json else (lambda s: print(s, file=sys.stderr)))
    if a.json:
        print(dumps(rep.to_dict()))
        return 0
    print(rep.table())
    if not rep.lint["ok"]:
        print(
            "WARNING: the fp32 model fails the Unity Sentis lint: " + "; ".join(rep.lint["problems"]), file=sys.stderr
        )
    if rep.mobile_usability:
        print(f"mobile usability: {rep.mobile_usability}")
    return 0


def _add_unity(sub):
    p = sub.add_parser("unity", help="assemble (or --verify) a Unity + OpenCVforUnity bundle")
    p.add_argument("--model", help="exported ONNX APR")
    p.add_argument("--db", help=".ksdb database")
    p.add_argument("--out", help="bundle folder (written atomically)")
    p.add_argument("--zip", action="store_true", help="also write OUT.zip")
    p.add_argument("--verify", metavar="DIR", help="check an existing bundle instead of building one")
    p.add_argument("--allow-convention-mismatch", action="store_true")
    p.add_argument("--json", action="store_true")


def run_unity(a) -> int:
    from ksapr.errors import BundleError
    from ksapr.unity_bridge.bundle import build_bundle, verify_bundle

    if a.verify:
        r = verify_bundle(a.verify)
        print(
            dumps(r)
            if a.json
            else f"{r['bundle']}: ok — {r['files']} files match the manifest, "
            f"model runs (pose {[f'{v:.3g}' for v in r['model_pose_on_image0']]} on stored image 0), "
            f"Unity Sentis compatible: {r['unity_compatible']}"
        )
        return 0
    if not (a.model and a.db and a.out):
        raise BundleError("need --model, --db and --out (or --verify DIR)")
    rep = build_bundle(a.model, a.db, a.out, a.zip, a.allow_convention_mismatch)
    if a.json:
        print(
            dumps(
                {
                    "out": str(rep.out),
                    "scene": rep.scene,
                    "files": rep.files,
                    "unity_compatible": rep.unity_compatible,
                    "problems": rep.problems,
                    "zip": str(rep.zip_path) if rep.zip_path else None,
                }
            )
        )
        return 0
    print(f"bundle for scene {rep.scene!r} → {rep.out}")
    for rel, f in rep.files.items():
        print(f"  {f['bytes'] / 1e6:>8.2f} MB  {rel}")
    if rep.zip_path:
        print(f"  zip: {rep.zip_path} ({rep.zip_path.stat().st_size / 1e6:.2f} MB)")
    return 0


def _add_inspect(sub):
    p = sub.add_parser("inspect", help="check every checksum of a .ksdb and describe it")
    p.add_argument("file")
    p.add_argument("--json", action="store_true")


def run_db(a) -> int:
    from ksapr.datasets import load_dataset
    from ksapr.export.dbpack import PackOptions, pack_dataset
    from ksapr.runtime.features import FeatureOptions

    ds = load_dataset(a.dataset, a.layout, a.split, a.poses, a.strict, a.allow_missing)
    if a.pose_frame:
        ds.pose_frame = a.pose_frame
    if a.camera_axes:
        ds.camera_axes = a.camera_axes
    d = ds.defaults
    img = FeatureOptions(resize=a.image_size[0], crop=a.image_size[1])
    feats = (
        None
        if a.features == "none"
        else FeatureOptions(
            resize=a.image_size[0], crop=a.image_size[1], detector=a.features, max_features=a.max_features
        )
    )
    quality = a.quality if a.quality is not None else (3 if a.encoding == "png" else 85)
    opts = PackOptions(
        encoding=a.encoding,
        quality=quality,
        features=feats,
        image=img,
        keypoint_dtype=a.keypoints,
        d_th=a.dth if a.dth is not None else d.d_th,
        gamma=a.gamma if a.gamma is not None else (None if a.calibrate else d.gamma),
        ratio=a.ratio if a.ratio is not None else d.ratio,
        calibrate=a.calibrate,
        calibration_pairs=a.calibration_pairs,
        seed=a.seed,
        workers=max(1, a.workers),
        progress=not (a.quiet or a.json),
    )
    s = pack_dataset(ds, a.out, opts)
    if a.json:
        print(
            dumps(
                {
                    "out": str(s.path),
                    "n_images": s.n_images,
                    "missing_images": s.n_missing,
                    "file_bytes": s.file_bytes,
                    "image_bytes": s.image_bytes,
                    "feature_bytes": s.feature_bytes,
                    "seconds": s.seconds,
                    "gamma": s.gamma,
                    "calibration": s.calibration,
                }
            )
        )
    else:
        if s.calibration:
            c = s.calibration
            if c.get("suggested_gamma") is None:
                print(f"calibration: {c['note']}")
            else:
                print(
                    f"calibration: {c['pairs']} pairs farther apart than d_th={opts.d_th}: good matches "
                    f"p50 {c['p50']:.0f}, p90 {c['p90']:.0f}, p99 {c['p99']:.0f}, max {c['max']} "
                    f"→ suggested γ = {c['suggested_gamma']}"
                )
        print(s.line())
    return 0


def inspect_info(path) -> dict:
    from ksapr.runtime.database import open_database

    with open_database(path) as db:
        db.verify()
        m = db.metadata
        sec = db.section_bytes()
        return {
            "file": str(path),
            "n_images": db.n,
            "image_size": list(db.image_size),
            "encoding": db.encoding,
            "features": m["feature_detector"] or None,
            "n_keypoints_total": db.n_keypoints(),
            "image_bytes": sec["image_bytes"],
            "feature_bytes": sec["feature_bytes"],
            "file_bytes": db.file_bytes,
            "params": {"d_th": db.params.d_th, "gamma": db.params.gamma, "ratio": db.params.ratio},
            "pose_frame": m["pose_frame"],
            "camera_axes": m["camera_axes"],
            "scene": m["scene"],
            "source_layout": m["source_layout"],
            "missing_images": m["extra"].get("missing_images"),
            "calibration": m["calibration"],
            "tool_version": m["tool_version"],
            "format_version": m["format_version"],
            "checksum_ok": True,
        }


def run_inspect(a) -> int:
    info = inspect_info(a.file)
    if a.json:
        print(dumps(info))
        return 0
    n = max(info["n_images"], 1)
    p = info["params"]
    print(
        f"{info['file']}: {info['n_images']} images {info['image_size'][0]}x{info['image_size'][1]} "
        f"{info['encoding']}, scene {info['scene']!r} ({info['source_layout']})"
    )
    print(f"  features: {info['features'] or 'none'} ({info['n_keypoints_total']} keypoints)")
    print(
        f"  bytes: images {info['image_bytes'] / n / 1024:.1f} KiB/image, features "
        f"{info['feature_bytes'] / n / 1024:.1f} KiB/image, file {info['file_bytes'] / 1e6:.2f} MB"
    )
    print(f"  params: d_th {p['d_th']:g}, γ {p['gamma']}, ratio {p['ratio']:g}")
    print(f"  poses: frame {info['pose_frame']!r}, camera axes {info['camera_axes']}")
    if info["missing_images"]:
        print(f"  {info['missing_images']} listed image(s) were missing at packing time")
    print("  checksums: ok")
    return 0


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="ksapr-export", description="Export APR models and databases for KS-APR.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    _add_model(sub)
    _add_db(sub)
    _add_inspect(sub)
    _add_unity(sub)
    return ap


@cli_entry
def main(argv=None) -> int:
    a = parser().parse_args(argv)
    return {"model": run_model, "db": run_db, "inspect": run_inspect, "unity": run_unity}[a.cmd](a)


if __name__ == "__main__":
    sys.exit(main())
