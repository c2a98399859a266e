import json
import subprocess
import sys

import pytest

pytest.importorskip("torch", reason="ksapr-demo trains an APR with torch (ksapr[export])")


def _quick(out):
    r = subprocess.run(
        [sys.executable, "-m", "ksapr.demo.run", "--quick", "--out", str(out), "--json"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("demo")
    return d / "a", _quick(d / "a"), _quick(d / "b")


@pytest.mark.slow
def test_demo_quick_end_to_end(runs):
    out, s, _ = runs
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
    assert s["calibration"]["suggested_gamma"] == s["gamma"] == s["calibration"]["max"]  # the paper's rule
    assert s["apr_training"]["epochs"] == 20  # the fixed epoch count: a time cap fails loudly instead


@pytest.mark.slow
def test_demo_tells_the_papers_story(runs):
    _, s, _ = runs
    per = s["per_test_sequence"]
    assert {q: v["role"] for q, v in per.items()} == {"seq-04": "revisit", "seq-05": "leave", "seq-06": "changed"}
    for v in per.values():
        share = v["keyframes"] / v["frames"]
        if v["role"] == "revisit":
            assert share >= 0.6, per  # revisits are kept …
        if v["role"] == "leave":
            assert share <= 0.1, per  # … the unknown is rejected …
    assert s["kept"]["n"] > 0
    assert s["kept"]["median_t"] <= 0.7 * s["all"]["median_t"]  # … and the error is cut by ≥ 30 %
    assert s["kept"]["high"] > s["all"]["high"]  # the (0.25 m, 2°) share rises


@pytest.mark.slow
def test_two_quick_runs_are_identical(runs):
    _, a, b = runs
    for k in ("all", "kept", "per_test_sequence", "gamma"):
        assert a[k] == b[k], k
