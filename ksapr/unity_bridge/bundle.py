"""``ksapr-export unity``: the bundle a Unity + OpenCVforUnity app drops into its project, and its verifier.

Layout::

    DIR/Assets/StreamingAssets/KSAPR/<scene>/model.onnx, database.ksdb, manifest.json
    DIR/Assets/KSAPR/Scripts/KsAprDatabase.cs, KsAprRetrieval.cs, PoseConversion.cs, KsAprLocalizer.cs
    DIR/README.md
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import stat
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ksapr import __version__
from ksapr.errors import BundleError, KsaprError
from ksapr.io import atomic_dir, atomic_path, check_output, files_under, read_bytes_bounded, read_json_bounded
from ksapr.io import sha256_file as sha256
from ksapr.runtime.conventions import check_conventions

HERE = Path(__file__).parent
TEMPLATES = HERE / "templates"
SCHEMA = HERE / "manifest.schema.json"
SCRIPTS = ("KsAprDatabase.cs", "KsAprRetrieval.cs", "PoseConversion.cs", "KsAprPipeline.cs", "KsAprLocalizer.cs")
MANIFEST_VERSION = 1


def _scene_name(s: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_.-]+", "_", s).strip("_.") or "scene"
    return s


def render_script(name: str, values: dict) -> str:
    text = (TEMPLATES / name).read_text()
    for k, v in values.items():
        text = text.replace("{{" + k + "}}", str(v))
    left = re.findall(r"\{\{[A-Z_]+\}\}", text)
    if left:
        raise BundleError(f"template {name}: unfilled placeholders {sorted(set(left))}")
    return text


@dataclass
class BundleReport:
    out: Path
    scene: str
    files: dict
    unity_compatible: bool
    problems: list
    zip_path: Path | None = None

    def to_dict(self) -> dict:
        return {
            "out": str(self.out),
            "scene": self.scene,
            "files": self.files,
            "unity_compatible": self.unity_compatible,
            "problems": self.problems,
            "zip": str(self.zip_path) if self.zip_path else None,
        }


@dataclass
class BundleVerification:
    """``ksapr-export unity --verify``: what the Python checks found (``problems``), the verdict of
    the bundle's own C# reader (``device_reader``: ``"ok"``, its error, or ``"unavailable: …"``)."""

    bundle: str
    scene: str
    files: int
    unity_compatible: bool
    problems: list[str] = field(default_factory=list)
    device_reader: str = "unavailable: not run"
    model_pose_on_image0: list[float] | None = None
    retrieved_for_it: int | None = None

    def failures(self) -> list[str]:
        out = list(self.problems)
        if not (self.device_reader == "ok" or self.device_reader.startswith("unavailable")):
            out.append(f"the bundle's C# reader: {self.device_reader}")
        return out

    @property
    def ok(self) -> bool:
        return not self.failures()

    def to_dict(self) -> dict:
        return {**asdict(self), "ok": self.ok}


def _load_onnx(model: str, load_external_data: bool = False):
    """The ONNX protobuf of ``model``, or :class:`BundleError` in one line (an ORT-format file — the
    kit's own ``--ort`` output — is named as such)."""
    import onnx

    from ksapr.io import _head

    try:
        if _head(Path(model), 8)[4:8] == b"ORTM":
            raise BundleError(
                f"{model}: an ORT-format model (ksapr-export model --ort); a bundle takes the .onnx it was "
                "converted from (Unity's Inference Engine imports ONNX)"
            )
        return onnx.load(str(model), load_external_data=load_external_data)
    except KsaprError:
        raise
    except Exception as e:  # protobuf DecodeError, a missing external data file, …
        raise BundleError(f"{model}: not a readable ONNX model ({type(e).__name__}: {str(e)[:200]})") from None


def external_data_files(m) -> list[str]:
    """The external-data locations (relative paths) the model's tensors name."""
    from onnx.external_data_helper import _get_all_tensors, uses_external_data

    out = []
    for t in _get_all_tensors(m):
        if uses_external_data(t):
            loc = {e.key: e.value for e in t.external_data}.get("location", "")
            if loc not in out:
                out.append(loc)
    return out


def copy_model(model: str, dest: Path) -> None:
    """``model`` as one self-contained ``dest``: a model with external data gets its tensors inlined
    (the bundle then carries them, under the 2 GB protobuf limit), else it is copied byte for byte."""
    import onnx

    m = _load_onnx(model)
    if not external_data_files(m):
        shutil.copyfile(model, dest)
        return
    full = _load_onnx(model, load_external_data=True)  # onnx refuses data outside the model's folder
    if full.ByteSize() >= 2**31 - 1:
        raise BundleError(f"{model}: with its external data the model exceeds ONNX's 2 GB single-file limit")
    onnx.save(full, str(dest))


def _model_and_db(model: str, db_path: str):
    from ksapr.export.unity_lint import lint_model
    from ksapr.runtime.apr import OnnxApr
    from ksapr.runtime.database import open_database

    m = _load_onnx(model)
    apr = OnnxApr(model)
    db = open_database(db_path)
    db.verify()
    lint = lint_model(m)
    return apr, db, lint


def build_manifest(apr, db, lint, scene: str, files: dict) -> dict:
    info = apr.info
    meta = db.metadata
    inp = apr.session.get_inputs()[0]
    pre = json.loads(info.preprocess.to_json())
    return {
        "format_version": MANIFEST_VERSION,
        "ksapr_version": __version__,
        "scene": scene,
        "files": files,
        "model": {
            "file": "model.onnx",
            "architecture": info.architecture,
            "opset": lint.opset,
            "input_name": inp.name,
            "input_shape": [d if isinstance(d, int) else str(d) for d in inp.shape],
            "input_range": info.metadata.get("input_range", "[0, 1]"),
            "color_order": info.metadata.get("color_order", "RGB"),
            "normalization": info.metadata.get("normalization", "in-graph"),
            "preprocess": pre,
            "output_name": "pose",
            "output": info.metadata.get("output", "pose [N,7]"),
            "pose_convention": "camera-to-world; x y z qw qx qy qz; unit quaternion",
        },
        "database": {
            "file": "database.ksdb",
            "n_images": db.n,
            "image_size": list(db.image_size),
            "encoding": db.encoding,
            "resize": int(meta["resize"]),
            "crop": int(meta["crop"]),
            "features": None
            if not db.has_features
            else {
                "detector": meta["feature_detector"],
                "params": meta["feature_params"],
                "max_features": meta["max_features"],
                "keypoint_dtype": meta["keypoint_dtype"],
            },
        },
        "params": {"d_th": db.params.d_th, "gamma": db.params.gamma, "ratio": db.params.ratio},
        "pose_frame": meta["pose_frame"],
        "camera_axes": meta["camera_axes"],
        "unity": {
            "compatible": lint.ok,
            "opset": lint.opset,
            "unsupported_ops": lint.unsupported + lint.quantized,
            "problems": lint.problems,
            "lint_source": lint.source,
        },
    }


def build_bundle(
    model: str,
    db_path: str,
    out: str,
    zip_: bool = False,
    allow_convention_mismatch: bool = False,
    warn=lambda s: print(s, file=sys.stderr),
) -> BundleReport:
    out = Path(out)
    zip_out = Path(str(out) + ".zip") if zip_ else None
    check_output(out, "bundle", (model, db_path))  # a Unity project or any other folder is never replaced
    check_output(zip_out, "zip", (model, db_path), "--zip")
    apr, db, lint = _model_and_db(model, db_path)
    if db.n == 0:
        raise BundleError(f"{db_path}: the database holds no images; a bundle needs at least one")
    info, meta = apr.info, db.metadata
    check_conventions(info.conventions(), meta, allow_mismatch=allow_convention_mismatch, warn=warn)
    if not lint.ok:
        warn(
            "WARNING: the model fails the Unity Sentis lint — "
            + "; ".join(lint.problems)
            + " (recorded in manifest.json; use the onnxruntime-unity plugin or re-export)"
        )
    scene = _scene_name(meta["scene"] or Path(db_path).stem)
    h, w = info.preprocess.size
    values = {
        "SCENE": scene,
        "KSAPR_VERSION": __version__,
        "D_TH": f"{db.params.d_th:g}",
        "GAMMA": db.params.gamma,
        "RATIO": f"{db.params.ratio:g}",
        "INPUT_H": h,
        "INPUT_W": w,
        "PREPROCESS_RULE": info.preprocess.rule,
        "SHORT_SIDE": info.preprocess.short_side or max(h, w),
        "FEAT_RESIZE": int(meta["resize"]),
        "FEAT_CROP": int(meta["crop"]),
    }
    with atomic_dir(out) as tmp:
        assets = tmp / "Assets" / "StreamingAssets" / "KSAPR" / scene
        scripts = tmp / "Assets" / "KSAPR" / "Scripts"
        assets.mkdir(parents=True)
        scripts.mkdir(parents=True)
        copy_model(model, assets / "model.onnx")  # with its external data, if it has any
        (assets / "database.ksdb").write_bytes(db.raw_bytes())  # exactly the bytes that were verified
        for name in SCRIPTS:
            (scripts / name).write_text(render_script(name, values))
        (tmp / "README.md").write_text(bundle_readme(scene, values, lint))
        files = {
            str(p.relative_to(tmp)): {"bytes": p.stat().st_size, "sha256": sha256(p)}
            for p in sorted(tmp.rglob("*"))
            if p.is_file()
        }
        manifest = build_manifest(apr, db, lint, scene, files)
        (assets / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    db.close()
    zip_path = None
    if zip_:
        zip_path = zip_out  # OUT + ".zip", never OUT with its suffix replaced
        with atomic_path(zip_path, suffix=".zip") as tmpzip:
            base = str(tmpzip)[:-4]
            shutil.make_archive(base, "zip", out)
            os.replace(base + ".zip", tmpzip)
    return BundleReport(out, scene, files, lint.ok, lint.problems, zip_path)


def read_manifest(root: Path) -> tuple[Path, dict]:
    """(path, manifest) — structurally valid, or :class:`BundleError` naming what is wrong."""
    if not root.is_dir():
        raise BundleError(f"{root}: not a folder; --verify takes a bundle folder")
    found = list(root.glob("Assets/StreamingAssets/KSAPR/*/manifest.json"))
    if len(found) != 1:
        raise BundleError(
            f"{root}: expected one Assets/StreamingAssets/KSAPR/<scene>/manifest.json, found {len(found)}"
        )
    mpath = found[0]
    man = read_json_bounded(mpath, "bundle manifest", 16 * 1024 * 1024, error=BundleError)
    if not isinstance(man, dict):
        raise BundleError(f"{mpath}: the manifest must be a JSON object, got {type(man).__name__}")
    files = man.get("files")
    if not isinstance(files, dict) or not all(isinstance(v, dict) for v in files.values()):
        raise BundleError(f"{mpath}: 'files' must map each bundle path to {{bytes, sha256}}")
    for key, typ in (("scene", str), ("model", dict), ("database", dict), ("params", dict), ("unity", dict)):
        if not isinstance(man.get(key), typ):
            raise BundleError(f"{mpath}: '{key}' is missing or not a {typ.__name__}")
    return mpath, man


def _file_problems(root: Path, mpath: Path, files: dict) -> list[str]:
    scene_rel = mpath.parent.relative_to(root).as_posix()
    bad = []
    base = root.resolve()
    for rel, f in files.items():
        p = root / rel
        if os.path.isabs(rel) or ".." in Path(rel).parts or not p.resolve().is_relative_to(base):
            bad.append(f"{rel}: lies outside the bundle")
        elif p.is_symlink() or not p.is_file():
            bad.append(f"{rel}: missing (or not a regular file)")
        elif p.stat().st_size != f.get("bytes"):
            bad.append(f"{rel}: {p.stat().st_size} bytes, manifest says {f.get('bytes')}")
        elif sha256(p) != f.get("sha256"):
            bad.append(f"{rel}: sha256 differs from the manifest")
    required = [f"Assets/KSAPR/Scripts/{s}" for s in SCRIPTS]
    required += [f"{scene_rel}/model.onnx", f"{scene_rel}/database.ksdb", "README.md"]
    bad += [f"{r}: not in the manifest" for r in required if r not in files]
    extra = sorted(files_under(root) - set(files) - {mpath.relative_to(root).as_posix()})
    bad += [f"{e}: in the bundle but not in the manifest" for e in extra]
    return bad


#: Where the kit's own C# lives: a bundle's .cs file is the kit's if it equals the file of the same
#: name here (so a change of the bundle's layout changes nothing in this rule).
KIT_SOURCES = (TEMPLATES, HERE / "sim", HERE / "device_check")
_PLACEHOLDER = re.compile(r"\{\{[A-Z_]+\}\}")
_PLAIN_VALUE = r"[A-Za-z0-9_.+\-]{0,128}"  # what a rendered placeholder may hold: a name, a number, a version


def kit_source(name: str) -> Path | None:
    """The installed kit's own source file named ``name`` (a basename, found anywhere under
    :data:`KIT_SOURCES`), or None."""
    for d in KIT_SOURCES:
        p = d / name
        if p.is_file():
            return p
        hits = sorted(q for q in d.rglob(name) if q.is_file())
        if hits:
            return hits[0]
    return None


def verified_code(path: Path) -> bytes:
    """The bytes of the bundle's source ``path`` (read once), if it is the kit's own: sha256 equal to
    the installed kit's file of the same name (for a template with placeholders: equal to it with each
    placeholder rendered as a plain name or number).  Else :class:`BundleError`: "modified reader,
    not run".  Callers compile these bytes, never the file again (it could change in between)."""
    kit = kit_source(path.name)
    if kit is None:
        raise BundleError(f"{path.name}: not a source file of this ksapr ({__version__}); modified reader, not run")
    mine = read_bytes_bounded(path, 16 * 1024 * 1024, "bundle script", error=BundleError)
    ref = kit.read_bytes()
    if hashlib.sha256(mine).digest() == hashlib.sha256(ref).digest():
        return mine
    text = ref.decode("utf-8")
    if _PLACEHOLDER.search(text):
        pattern = _PLAIN_VALUE.join(re.escape(x) for x in _PLACEHOLDER.split(text))
        try:
            if re.fullmatch(pattern, mine.decode("utf-8"), re.DOTALL):
                return mine
        except UnicodeDecodeError:
            pass
    raise BundleError(f"{path.name}: sha256 differs from this ksapr's ({__version__}) {kit.parent.name}/{kit.name}; "
                      "modified reader, not run")  # fmt: skip


def modified_code(path: Path) -> str | None:
    """None if :func:`verified_code` accepts ``path``, else why not."""
    try:
        verified_code(path)
    except BundleError as e:
        return str(e)
    return None


def snapshot_code(paths, dest: Path) -> list[Path]:
    """Each bundle source proved to be the kit's own (:func:`verified_code`), written under its own
    name into the private folder ``dest``: what is compiled.  BundleError for the first that is not."""
    out = []
    for p in paths:
        q = dest / Path(p).name
        q.write_bytes(verified_code(Path(p)))
        out.append(q)
    return out


def tree_problems(root: Path) -> list[str]:
    """Symbolic links (to files or folders, anywhere in the bundle) and special files (FIFOs,
    devices, sockets): a bundle holds folders and regular files only.  Not followed."""
    bad = []
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for n in dirnames + filenames:
            p = Path(dirpath) / n
            st = os.lstat(p)
            rel = p.relative_to(root).as_posix()
            if stat.S_ISLNK(st.st_mode):
                bad.append(f"{rel}: is a symbolic link (to {os.readlink(p)}); a bundle holds no links")
            elif not (stat.S_ISDIR(st.st_mode) or stat.S_ISREG(st.st_mode)):
                bad.append(f"{rel}: is not a regular file or folder")
    return bad


def check_bundle(path: str, device_reader: bool = True) -> BundleVerification:
    """Every check of ``--verify``, collected (never raises for what it finds; an unreadable
    manifest is a :class:`BundleError`).  ``problems`` are the Python checks' findings;
    ``device_reader`` the verdict of the bundle's own C# reader under mono — run only once every
    file matches the manifest (no link, nothing extra) and only if the reader is byte for byte the
    kit's own (:func:`modified_code`); the bundle's code never runs before that."""
    root = Path(path)
    mpath, man = read_manifest(root)
    files = man["files"]
    scene_dir = mpath.parent
    rep = BundleVerification(str(root), man["scene"], len(files), bool(man["unity"].get("compatible")))
    rep.problems = tree_problems(root) + _file_problems(root, mpath, files)
    if not rep.problems:  # every C# file must be the kit's own, run or not (Unity compiles them all)
        rep.problems += [why for rel in sorted(files) if rel.endswith(".cs") and (why := modified_code(root / rel))]
    if rep.problems:  # the files are not what the manifest says, or not the kit's: do not run them
        modified = [p for p in rep.problems if p.startswith("KsAprDatabase.cs:")]
        rep.device_reader = f"error: {modified[0]}" if modified else "not run: the bundle failed its manifest checks"
        return rep
    try:
        apr, db, lint = _model_and_db(str(scene_dir / "model.onnx"), str(scene_dir / "database.ksdb"))
    except KsaprError as e:
        rep.problems.append(str(e))
    else:
        try:
            _model_checks(rep, man, files, apr, db, lint)
        finally:
            db.close()
    if device_reader:
        rep.device_reader = _run_device_reader(root, files, scene_dir / "database.ksdb")
    return rep


def _run_device_reader(root: Path, files: dict, db_file: Path) -> str:
    """The verdict of the bundle's KsAprDatabase.cs (found by name among the manifest's files)."""
    from ksapr.unity_bridge.device import device_reader_verdict

    readers = [root / rel for rel in files if Path(rel).name == "KsAprDatabase.cs"]
    if len(readers) != 1 or not db_file.is_file():
        return "error: the bundle lacks KsAprDatabase.cs or database.ksdb"
    from ksapr.cache import temp_dir

    with temp_dir("verify") as d:
        try:
            (reader,) = snapshot_code(readers, d)
        except BundleError as e:
            return f"error: {e}"
        return device_reader_verdict(db_file, reader)


def _model_checks(rep: BundleVerification, man: dict, files: dict, apr, db, lint) -> None:
    if db.n == 0:
        rep.problems.append("the bundle's database holds no images")
        return
    want = build_manifest(apr, db, lint, man["scene"], files)
    for key in ("model", "database", "params", "pose_frame", "camera_axes", "unity"):
        if want[key] != man.get(key):
            rep.problems.append(f"manifest '{key}' does not match the files ({man.get(key)!r} vs {want[key]!r})")
    img = cv2.cvtColor(db.image(0), cv2.COLOR_GRAY2BGR)
    pose = apr.infer(apr.preprocess(img))
    if pose.shape != (1, 7) or not np.all(np.isfinite(pose)):
        rep.problems.append(f"model output on a stored image is not a finite [1,7] pose: {pose.tolist()}")
    else:
        from ksapr.runtime.retrieval import PoseRetriever

        rep.model_pose_on_image0 = pose[0].tolist()
        rep.retrieved_for_it = int(
            PoseRetriever(db.positions, db.rotations, db.params.d_th).query(pose[0, :3], pose[0, 3:])
        )


def verify_bundle(path: str, device_reader: bool = True) -> BundleVerification:
    """:func:`check_bundle`, raising :class:`BundleError` with every problem (the C# reader's
    failure included; an unavailable mono is reported, not a failure)."""
    rep = check_bundle(path, device_reader)
    if not rep.ok:
        raise BundleError(f"{path}: " + "; ".join(rep.failures()))
    return rep


def bundle_readme(scene: str, v: dict, lint) -> str:
    compat = "passes" if lint.ok else "FAILS (" + "; ".join(lint.problems) + ")"
    return f"""# KS-APR bundle for scene `{scene}` (ksapr {__version__})

## Packages
- Unity Inference Engine (`com.unity.ai.inference`, formerly Sentis) — runs `model.onnx` (opset ≤ 15).
  The model {compat} the Sentis operator lint. Alternative: the onnxruntime-unity plugin, which
  can load `model.onnx` (or an int8 / ORT-format export) straight from StreamingAssets.
- OpenCV for Unity 3.x (Enox Software): `OpenCVForUnity.CoreModule`, `.Features2dModule`
  (SIFT, BFMatcher / DescriptorMatcher), `.ImgcodecsModule`, `.ImgprocModule`, `.UnityIntegration`.
- AR Foundation (ARKit / ARCore) for tracking between keyframes.

## Steps
1. Copy `Assets/` into your project (`Assets/StreamingAssets/KSAPR/{scene}/` holds the model, the
   database and `manifest.json`; `Assets/KSAPR/Scripts/` the C# scripts).
2. Inference Engine imports ONNX only from the Assets folder proper: copy `model.onnx` to e.g.
   `Assets/KSAPR/Models/` and assign it to the `modelAsset` field of `KsAprLocalizer`.
3. Add `KsAprLocalizer` to a GameObject; set `arCamera` to the AR Camera's transform (XR Origin).
4. Each camera frame (e.g. from `ARCameraManager.TryAcquireLatestCpuImage`, converted to a
   `Texture2D`): call `TrySubmit(texture, name)` — it never blocks and returns false while a frame is
   in flight (that frame is dropped). Subscribe to `OnResult(FrameResult)` (keyframe, reason, matches,
   database index, per-stage ms) and `OnPose(position, rotation, isKeyframe)`: keyframes carry the
   verified APR pose, other frames the pose bridged by AR tracking. `mode` = `fast` (stored descriptors,
   query SIFT on a worker thread while the APR runs on the GPU) or `paper`.
5. On Android, StreamingAssets are inside the APK: load `database.ksdb` with `UnityWebRequest`
   and pass the bytes to `KsAprDatabase.Load`.

## What the scripts do
- `KsAprDatabase.cs`: dependency-free `.ksdb` reader (bounds checks, identifier, version, CRC32).
- `KsAprRetrieval.cs`: paper Algorithm 1, exactly as the Python runtime (last of equal minima wins).
- `PoseConversion.cs`: dataset camera-to-world pose → Unity (left-handed, Y up): world Y flipped,
  camera axes from the database's `camera_axes`.
- `KsAprPipeline.cs`: the Python reference's pipeline rule for rule (APR input, feature image, SIFT with
  the stored parameters, retrieval, stored descriptors or SIFT on the stored image, `knnMatch(k=2)`,
  ratio test, γ), reading every parameter from `database.ksdb` and `manifest.json`; Unity-free, so
  `ksapr-export unity --simulate` runs this very file under mono on native OpenCV.
- `KsAprLocalizer.cs`: the MonoBehaviour: APR (Inference Engine, async readback) ∥ query SIFT → ratio
  {v["RATIO"]} → keyframe iff ≥ γ = {v["GAMMA"]} good matches (d_th {v["D_TH"]}).
  Model input {v["INPUT_H"]}×{v["INPUT_W"]} RGB in [0, 1] ({v["PREPROCESS_RULE"]}); feature images
  {v["FEAT_RESIZE"]}² → centre crop {v["FEAT_CROP"]}², gray.
"""
