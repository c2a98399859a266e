import json
import subprocess
import sys

import pytest

pytest.importorskip("torch", reason="ksapr-demo trains an APR with torch (ksapr[export])")


@pytest.mark.slow
def test_demo_quick_end_to_end(tmp_path):
    out = tmp_path / "demo"
    r = subprocess.run(
        [sys.executable, "-m", "ksapr.demo.run", "--quick", "--out", str(out), "--json"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    scene = out / "scene" / "ksapr-room"
    assert (scene / "TrainSplit.txt").is_file() and (scene / "TestSplit.txt").is_file()
    assert list((scene / "seq-01").glob("frame-*.color.png")) and list((scene / "seq-01").glob("frame-*.pose.txt"))
    for f in (
        "apr.onnx",
        "apr.pth",
        "ksapr-room.ksdb",
        "trajectory.png",
        "summary.json",
        "kept.txt",
        "results_fast.jsonl",
        "results_paper.jsonl",
        "bench/bench.md",
    ):
        assert (out / f).is_file(), f
    assert (out / "unity_bundle" / "Assets" / "StreamingAssets" / "KSAPR" / "ksapr-room" / "manifest.json").is_file()
    assert s["modes_agree"] >= 0.99
    assert s["all"]["n"] == sum(v["frames"] for v in s["per_test_sequence"].values())
    assert s["calibration"]["suggested_gamma"] == s["gamma"]
    # The paper's effect: frames are kept, and they are more accurate than all frames.
    assert s["kept"]["n"] > 0
    assert s["kept"]["median_t"] < s["all"]["median_t"]
    # The test sequence that leaves the training area yields (almost) no keyframes.
    roles = {q: v["role"] for q, v in s["per_test_sequence"].items()}
    assert roles == {"seq-04": "revisit", "seq-05": "leave", "seq-06": "changed"}
    assert s["apr_training"]["epochs"] == 20  # the fixed epoch count: a time cap fails loudly instead
    leave = s["per_test_sequence"]["seq-05"]
    assert leave["keyframes"] <= 0.2 * leave["frames"]
