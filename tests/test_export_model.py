import json
import subprocess
import sys

import numpy as np
import onnx
import pytest

torch = pytest.importorskip("torch", reason="torch (ksapr[export]) is needed to export models")

from ksapr.errors import ModelExportError  # noqa: E402
from ksapr.export.models.adapters import matrix_to_quaternion, polar_rotation  # noqa: E402
from ksapr.export.models.recipe import recipe_state_dict  # noqa: E402
from ksapr.export.onnx_export import ARCHS, ExportOptions, build_canonical, export_model, load_checkpoint  # noqa: E402
from ksapr.pose import matrix_to_quat, quat_to_matrix, rotation_error_deg  # noqa: E402
from ksapr.runtime.apr import OnnxApr  # noqa: E402

MEAN = np.array([0.485, 0.456, 0.406], np.float32).reshape(1, 3, 1, 1)
STD = np.array([0.229, 0.224, 0.225], np.float32).reshape(1, 3, 1, 1)
OFFICIAL = {  # fixture name → (arch, dataset, needs ImageNet normalisation of the reference input)
    "posenet_resnet34": ("posenet-resnet34", "7scenes", True),
    "dfnet": ("dfnet", "7scenes", False),
    "ems_transposenet_7scenes": ("ms-transformer", "7scenes", True),
    "ems_transposenet_cambridge": ("ms-transformer", "cambridge", True),
}


def test_polar_and_quaternion_are_exact_enough():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(300, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    r = quat_to_matrix(q)
    noisy = torch.tensor(r + rng.normal(scale=0.05, size=r.shape), dtype=torch.float64)
    u, _, vt = np.linalg.svd(noisy.numpy())
    ref = u @ vt
    assert np.abs(polar_rotation(noisy).numpy() - ref).max() < 1e-9
    q2 = matrix_to_quaternion(torch.tensor(r, dtype=torch.float64)).numpy()
    assert rotation_error_deg(q, q2).max() < 1e-5


@pytest.mark.parametrize("name", sorted(OFFICIAL))
def test_official_keys_and_reference_outputs(shared_data, name, tmp_path):
    arch, ds, normalized = OFFICIAL[name]
    d = shared_data / "official-apr"
    entries = json.loads((d / f"{name}.keys.json").read_text())["state_dict"]
    ref = np.load(d / f"{name}.ref.npz")
    net, _select = ARCHS[arch].build(ds, None)
    mine = [[k, list(v.shape), str(v.dtype).replace("torch.", "")] for k, v in net.state_dict().items()]
    assert mine == entries  # every key, shape and dtype, in order
    sd = recipe_state_dict(entries)
    net.load_state_dict(sd, strict=True)
    net.eval()
    x = torch.from_numpy(ref["input"])
    with torch.no_grad():
        y = net(x)
    if arch == "posenet-resnet34":
        outs = {"position": y[0], "rotation": y[1]}
    elif arch == "dfnet":
        outs = {"predict": y}
    else:
        outs = {"pose": y[0], "scene_log_distr": y[1]}
    for k, v in outs.items():
        scale = max(1.0, float(np.abs(ref[k]).max()))
        assert np.abs(v.numpy() - ref[k]).max() <= 1e-4 * scale, k

    # Through the checkpoint loader (nested + DataParallel prefix) and the ONNX export.
    ckpt = tmp_path / "ckpt.pth"
    torch.save({"epoch": 3, "state_dict": {"module." + k: v for k, v in sd.items()}}, ckpt)
    out = tmp_path / f"{name}.onnx"
    rep = export_model(
        ExportOptions(arch, str(ckpt), str(out), layout=ds, quat_convention="c2w", latency_runs=2),
        progress=lambda s: None,
    )
    assert rep.rows[0].lint_ok
    x01 = ref["input"] * STD + MEAN if normalized else ref["input"]
    apr = OnnxApr(out, threads=2)
    pose = apr.infer(x01.astype(np.float32))
    if arch == "posenet-resnet34":
        t_ref, q_ref = ref["position"], ref["rotation_l2normalized"]
    elif arch == "dfnet":
        m = ref["predict"].reshape(3, 4).astype(np.float64)
        u, _, vt = np.linalg.svd(m[:, :3])
        r = u @ vt * np.sign(np.linalg.det(u @ vt))
        from ksapr.pose import matrix_to_quat

        t_ref, q_ref = m[None, :, 3], matrix_to_quat(r)[None]
    else:
        t_ref, q_ref = ref["pose"][:, :3], ref["pose"][:, 3:] / np.linalg.norm(ref["pose"][:, 3:])
    scale = max(1.0, float(np.abs(t_ref).max()))
    assert np.abs(pose[:, :3] - t_ref).max() <= 1e-3 * scale
    assert rotation_error_deg(pose[:, 3:].astype(np.float64), q_ref.astype(np.float64)).max() < 0.05
    assert np.allclose(np.linalg.norm(pose[:, 3:], axis=1), 1.0, atol=1e-5)


def test_metadata_and_runtime_contract(tmp_path):
    out = tmp_path / "p.onnx"
    rep = export_model(
        ExportOptions("posenet-resnet34", "random", str(out), layout="cambridge", latency_runs=2),
        progress=lambda s: None,
    )
    m = onnx.load(str(out))
    meta = {p.key: p.value for p in m.metadata_props}
    for k in (
        "architecture",
        "input_size",
        "preprocess",
        "mean",
        "std",
        "color_order",
        "pose_frame",
        "camera_axes",
        "version",
        "checkpoint_sha256",
    ):
        assert "ksapr." + k in meta
    assert m.opset_import[0].version == 15
    assert [i.name for i in m.graph.input] == ["image"] and [o.name for o in m.graph.output] == ["pose"]
    assert "w2c" in meta["ksapr.quat_convention"]  # Cambridge-trained PoseNet predicts w2c; conjugated
    apr = OnnxApr(out)
    assert apr.info.preprocess.size == (224, 224) and apr.info.camera_axes == "opencv"
    img = (np.random.default_rng(0).random((480, 640, 3)) * 255).astype(np.uint8)
    assert apr.infer(np.concatenate([apr.preprocess(img)] * 3)).shape == (3, 7)  # dynamic batch
    assert rep.rows[0].parity_t is not None and rep.torch_latency_ms > 0


def test_frame_stats_bake_dataset_poses(tmp_path):
    stats = np.array([[0.0, -1, 0, 1.5], [1, 0, 0, -2], [0, 0, 1, 0.5]])
    f = tmp_path / "pose_avg_stats.txt"
    np.savetxt(f, stats)
    base = ExportOptions("dfnet", "random", str(tmp_path / "a.onnx"), input_size=(64, 64))
    plain, plain_meta, _, _ = build_canonical(base)
    assert plain_meta["camera_axes"] == "opengl" and plain_meta["pose_frame"].startswith("dfnet label frame")
    baked, meta, _, _ = build_canonical(
        ExportOptions(
            "dfnet", "random", str(tmp_path / "b.onnx"), input_size=(64, 64), frame_stats=str(f), layout="7scenes"
        )
    )
    # Not told its dataset family, a model with baked stats records no frame at all.
    _, unknown, _, _ = build_canonical(
        ExportOptions("dfnet", "random", str(tmp_path / "c.onnx"), input_size=(64, 64), frame_stats=str(f))
    )
    assert unknown["pose_frame"] == "" and unknown["camera_axes"] == ""
    baked.net.load_state_dict(plain.net.state_dict())
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        raw = plain.net(x).reshape(-1, 3, 4).double()
        p = baked(x).double().numpy()
    mflip = np.diag([1.0, -1, -1, 1])
    a4 = np.vstack([stats, [0, 0, 0, 1]])
    for i in range(2):
        l4 = np.vstack([raw[i].numpy(), [0, 0, 0, 1]])
        want = a4 @ mflip @ l4 @ mflip
        assert np.allclose(p[i, :3], want[:3, 3], atol=1e-4)
        u, _, vt = np.linalg.svd(want[:3, :3])  # the rotation: nearest orthogonal matrix, reflections negated
        r = u @ vt
        r = r if np.linalg.det(r) > 0 else -r
        assert rotation_error_deg(p[i, 3:], matrix_to_quat(r)) < 0.01
    assert meta["camera_axes"] == "opencv"


def test_custom_model_and_bad_inputs(tmp_path, monkeypatch):
    (tmp_path / "mymods.py").write_text(
        "import torch\n"
        "class Tiny(torch.nn.Module):\n"
        "    def __init__(self):\n"
        "        super().__init__(); self.c = torch.nn.Conv2d(3, 8, 3, 2); self.fc = torch.nn.Linear(8, 7)\n"
        "    def forward(self, x):\n"
        "        return self.fc(self.c(x).mean((2, 3)))\n"
        "def make():\n    return Tiny()\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    rep = export_model(
        ExportOptions(
            "mymods:make", "random", str(tmp_path / "t.onnx"), output="xyzq", input_size=(48, 64), latency_runs=2
        ),
        progress=lambda s: None,
    )
    assert rep.rows[0].lint_ok and OnnxApr(tmp_path / "t.onnx").info.preprocess.size == (48, 64)
    with pytest.raises(ModelExportError, match="--output"):
        build_canonical(ExportOptions("mymods:make", "random", "x.onnx"))
    with pytest.raises(ModelExportError, match="224x224 only"):
        build_canonical(ExportOptions("ms-transformer", "random", "x.onnx", input_size=(256, 256)))
    bad = tmp_path / "bad.pth"
    torch.save({"model": {"fc_last.weight": torch.zeros(2048, 512), "extra.bias": torch.zeros(3)}}, bad)
    with pytest.raises(ModelExportError) as e:
        build_canonical(ExportOptions("posenet-resnet34", str(bad), "x.onnx"))
    msg = str(e.value)
    assert "missing" in msg and "unexpected: extra.bias" in msg and "base_model.0.weight" in msg
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(ModelExportError, match="cannot load"):
        load_checkpoint(str(tmp_path / "junk.pth"))


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "ksapr.export.cli", *args], capture_output=True, text=True)


def test_cli_errors_exit_2_and_nothing_written(tmp_path):
    out = tmp_path / "m.onnx"
    for args, msg in (
        (["nope", "--weights", "random"], "unknown architecture"),
        (["posenet-resnet34", "--weights", str(tmp_path / "none.pth")], "no such checkpoint"),
        (["posenet-resnet34", "--weights", "random", "--input-size", "8", "8"], "out of range"),
    ):
        r = run_cli("model", *args, "--out", str(out))
        assert r.returncode == 2 and r.stderr.startswith("error: ") and msg in r.stderr, r.stderr
        assert "Traceback" not in r.stderr
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".ksapr-export")]


def test_variants_int8_fp16_ort(tmp_path):
    r = run_cli(
        "model",
        "posenet-resnet34",
        "--weights",
        "random",
        "--out",
        str(tmp_path / "p.onnx"),
        "--quantize",
        "int8",
        "--fp16",
        "--ort",
        "--json",
    )
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    rows = {x["variant"]: x for x in d["rows"]}
    assert set(rows) == {"fp32", "int8", "fp16", "ort"}
    assert rows["int8"]["bytes"] < 0.4 * rows["fp32"]["bytes"] and not rows["int8"]["lint_ok"]  # QDQ ops: not Sentis
    assert rows["fp16"]["bytes"] < 0.6 * rows["fp32"]["bytes"]
    assert (tmp_path / "p.ort").is_file() and d["mobile_usability"]
    for x in rows.values():
        assert np.isfinite(x["latency_ms"]) and x["parity_r_deg"] is not None
    # Independently of the export's own check: each variant, on images it has not seen, stays within
    # its stated tolerance of the fp32 model.
    from ksapr.export.variants import TOLERANCES, within_tolerance
    from ksapr.export.verify import session, synthetic_images

    apr = OnnxApr(tmp_path / "p.onnx")
    x = np.concatenate([apr.preprocess(im) for im in synthetic_images(6, seed=11)])
    ref = session(str(tmp_path / "p.onnx"), 2).run(["pose"], {"image": x})[0]
    for v, f in (("int8", "p.int8.onnx"), ("fp16", "p.fp16.onnx"), ("ort", "p.ort")):
        ok, dt, dr = within_tolerance(v, session(str(tmp_path / f), 2).run(["pose"], {"image": x})[0], ref)
        assert ok, (v, dt, dr, TOLERANCES[v])
        assert rows[v]["within_tolerance"] is True
