"""Model export figures, one run on this machine (2 threads by default).

    python benchmarks/bench_export.py [--archs posenet-resnet34 dfnet ms-transformer] [--json]

Per architecture at its native input size: ORT fp32 ÷ torch eager latency, int8 (static QDQ,
calibrated on the fox photos when ../shared/data is present, else on generated images) ÷ fp32 latency
and its pose deviation from fp32, and — when ../shared/data/official-apr is present — parity with the
official networks' reference outputs (recipe weights) in torch and after ONNX export.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import torch
from shared_data import SHARED

from ksapr.export.models.recipe import recipe_state_dict
from ksapr.export.onnx_export import ARCHS, ExportOptions, export_model, image_files
from ksapr.pose import matrix_to_quat, rotation_error_deg
from ksapr.runtime.apr import OnnxApr

FIXTURES = {
    "posenet-resnet34": ["posenet_resnet34"],
    "dfnet": ["dfnet"],
    "ms-transformer": ["ems_transposenet_7scenes", "ems_transposenet_cambridge"],
}
MEAN = np.array([0.485, 0.456, 0.406], np.float32).reshape(1, 3, 1, 1)
STD = np.array([0.229, 0.224, 0.225], np.float32).reshape(1, 3, 1, 1)


def official_parity(arch: str, name: str, tmp: Path) -> dict:
    d = SHARED / "official-apr"
    entries = json.loads((d / f"{name}.keys.json").read_text())["state_dict"]
    ref = np.load(d / f"{name}.ref.npz")
    ds = "cambridge" if "cambridge" in name else "7scenes"
    net, _ = ARCHS[arch].build(ds, None)
    sd = recipe_state_dict(entries)
    net.load_state_dict(sd, strict=True)
    net.eval()
    with torch.no_grad():
        y = net(torch.from_numpy(ref["input"]))
    if arch == "posenet-resnet34":
        raw = {"position": y[0], "rotation": y[1]}
        t_ref, q_ref = ref["position"], ref["rotation_l2normalized"]
    elif arch == "dfnet":
        raw = {"predict": y}
        m = ref["predict"].reshape(3, 4).astype(np.float64)
        u, _, vt = np.linalg.svd(m[:, :3])
        t_ref, q_ref = m[None, :, 3], matrix_to_quat(u @ vt * np.sign(np.linalg.det(u @ vt)))[None]
    else:
        raw = {"pose": y[0], "scene_log_distr": y[1]}
        t_ref, q_ref = ref["pose"][:, :3], ref["pose"][:, 3:] / np.linalg.norm(ref["pose"][:, 3:])
    torch_rel = max(
        float(np.abs(v.numpy() - ref[k]).max()) / max(1.0, float(np.abs(ref[k]).max())) for k, v in raw.items()
    )
    ckpt = tmp / f"{name}.pth"
    torch.save(sd, ckpt)
    out = tmp / f"{name}.onnx"
    export_model(
        ExportOptions(arch, str(ckpt), str(out), layout=ds, quat_convention="c2w", latency_runs=2),
        progress=lambda s: None,
    )
    x = ref["input"] * STD + MEAN if arch != "dfnet" else ref["input"]
    pose = OnnxApr(out).infer(x.astype(np.float32))
    onnx_t = float(np.abs(pose[:, :3] - t_ref).max()) / max(1.0, float(np.abs(t_ref).max()))
    onnx_r = float(rotation_error_deg(pose[:, 3:].astype(np.float64), q_ref.astype(np.float64)).max())
    return {"fixture": name, "torch_max_rel_err": torch_rel, "onnx_pos_rel_err": onnx_t, "onnx_rot_err_deg": onnx_r}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--archs", nargs="+", default=list(ARCHS))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    fox = image_files(str(SHARED / "fox" / "images")) if (SHARED / "fox").is_dir() else []
    res = {"threads": a.threads, "calibration": "fox photos" if fox else "generated images", "archs": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for arch in a.archs:
            rep = export_model(
                ExportOptions(
                    arch,
                    "random",
                    str(tmp / f"{arch}.onnx"),
                    quantize="int8",
                    calibration_images=fox[:16],
                    parity_images=fox[:4],
                    threads=a.threads,
                    latency_runs=30,
                ),
                progress=lambda s: None,
            )
            d = rep.to_dict()
            fp32, int8 = d["rows"][0], d["rows"][1]
            r = {
                "input_size": list(rep.input_size),
                "ort_fp32_ms": fp32["latency_ms"],
                "torch_ms": rep.torch_latency_ms,
                "ort_over_torch": d["ort_over_torch"],
                "int8_ms": int8["latency_ms"],
                "int8_over_fp32": int8["over_fp32"],
                "int8_dev_t": int8["parity_t"],
                "int8_dev_r_deg": int8["parity_r_deg"],
                "int8_note": int8["note"],
                "parity_ort_vs_torch_t": fp32["parity_t"],
                "parity_ort_vs_torch_r_deg": fp32["parity_r_deg"],
                "official": [],
            }
            if (SHARED / "official-apr").is_dir():
                r["official"] = [official_parity(arch, n, tmp) for n in FIXTURES[arch]]
            res["archs"][arch] = r
    if a.json:
        print(json.dumps(res, indent=1))
        return
    print(f"threads {a.threads}; int8 calibration: {res['calibration']}")
    print(
        f"{'arch':<18}{'input':>9}{'ORT ms':>9}{'torch ms':>10}{'ORT/torch':>10}{'int8 ms':>9}{'int8/fp32':>10}"
        f"{'int8 Δt':>10}{'int8 Δr°':>10}"
    )
    for arch, r in res["archs"].items():
        print(
            f"{arch:<18}{'x'.join(map(str, r['input_size'])):>9}{r['ort_fp32_ms']:>9.1f}{r['torch_ms']:>10.1f}"
            f"{r['ort_over_torch']:>10.2f}{r['int8_ms']:>9.1f}{r['int8_over_fp32']:>10.2f}{r['int8_dev_t']:>10.2e}"
            f"{r['int8_dev_r_deg']:>10.3f}"
        )
    print("parity with the official networks (recipe weights, real fox input):")
    for r in res["archs"].values():
        for o in r["official"]:
            print(
                f"  {o['fixture']:<28} torch max rel err {o['torch_max_rel_err']:.1e}   ONNX position rel err "
                f"{o['onnx_pos_rel_err']:.1e}, rotation {o['onnx_rot_err_deg']:.2e}°"
            )
    print("targets: ORT/torch ≤ 0.5 for posenet-resnet34; int8/fp32 ≤ 0.6")


if __name__ == "__main__":
    main()
