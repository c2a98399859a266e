"""Fast-mode scheduling: the measured thread split (cached), speculation that never blocks the next
frame, and the camera-like frame source."""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from synth import make_7scenes, make_pose_onnx

from ksapr.datasets import load_dataset
from ksapr.export.dbpack import PackOptions, pack_dataset
from ksapr.posefile import write_poses
from ksapr.runtime import CameraFrame, KeyframeSelector, SelectorOptions
from ksapr.runtime.threads import Speculation, candidates


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("thr")
    root = make_7scenes(d / "s", n=5)
    pack_dataset(load_dataset(root), d / "s.ksdb", PackOptions(d_th=0.5, gamma=5, progress=False))
    test = load_dataset(root, split="test").poses
    write_poses(d / "gt.txt", test)
    model = make_pose_onnx(d / "m.onnx", [0, 0, 0, 1, 0, 0, 0], size=(32, 32))
    return root, d, model, test


def _nice(tid: int) -> int:
    return int(Path(f"/proc/self/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()[16])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice is read from /proc")
def test_abandoned_speculation_runs_at_the_lowest_priority():
    go = threading.Event()
    s = Speculation(lambda: go.wait(10) and 7)
    assert _nice(s._tid) == _nice(threading.get_native_id())
    s.abandon()
    assert _nice(s._tid) == 19  # it finishes alone, on CPU the next frame leaves idle
    go.set()
    assert s.result() == 7


def test_split_candidates_never_oversubscribe():
    for n in (1, 2, 4, 8):
        for a, b, overlap in candidates(n):
            assert (a + b <= max(n, 2)) if overlap else (a, b) == (n, n)


def test_fast_split_is_measured_then_cached_and_explicit_wins(scene, tmp_path, monkeypatch):
    _, d, model, _ = scene
    monkeypatch.setenv("KSAPR_CACHE_DIR", str(tmp_path / "cache"))
    with KeyframeSelector(SelectorOptions(d / "s.ksdb", model=model, mode="fast")) as s:
        first = s.split
    assert first.source == "measured" and len(first.candidates_ms) == len(candidates(2))
    assert (tmp_path / "cache" / "thread_splits.json").is_file()
    with KeyframeSelector(SelectorOptions(d / "s.ksdb", model=model, mode="fast")) as s:
        again = s.split
    assert again.source == "cache" and (again.ort, again.cv, again.overlap) == (first.ort, first.cv, first.overlap)
    with KeyframeSelector(SelectorOptions(d / "s.ksdb", model=model, mode="fast", ort_threads=2, cv_threads=1)) as s:
        assert s.split.source == "explicit" and (s.ort_threads, s.cv_threads) == (2, 1)


def test_camera_frames_decide_as_files_do(scene, tmp_path, monkeypatch):
    root, d, model, test = scene
    monkeypatch.setenv("KSAPR_CACHE_DIR", str(tmp_path / "cache"))
    for mode in ("paper", "fast"):
        with KeyframeSelector(SelectorOptions(d / "s.ksdb", model=model, predictions=d / "gt.txt", mode=mode)) as s:
            files = [s.process_file(root / n, n) for n in test.names]
            frames = [s.process_frame(CameraFrame.from_file(root / n, n)) for n in test.names]
            lumas = [s.process_frame(CameraFrame.from_file(root / n, n, luma=True)) for n in test.names]
        key = [(r.keyframe, r.matches, r.db_index) for r in files]
        assert (
            key
            == [(r.keyframe, r.matches, r.db_index) for r in frames]
            == [(r.keyframe, r.matches, r.db_index) for r in lumas]
        )
        assert all("decode" not in r.timings for r in frames)  # decoding is the frame source's


def test_no_candidate_speculation_does_not_hold_up_the_next_frame(scene, tmp_path, monkeypatch):
    """A structural check (timings belong to the benchmark): the abandoned speculation is not waited
    for — the next frame starts its own at once, in a new thread."""
    root, d, model, test = scene
    monkeypatch.setenv("KSAPR_CACHE_DIR", str(tmp_path / "cache"))
    far = test.subset(range(len(test)))
    far.t = far.t + 100.0
    write_poses(tmp_path / "far.txt", far)
    opts = SelectorOptions(
        d / "s.ksdb", model=model, predictions=tmp_path / "far.txt", mode="fast", ort_threads=1, cv_threads=1
    )
    with KeyframeSelector(opts) as s:
        r1 = s.process_file(root / test.names[0], test.names[0])
        first = s._last_speculation
        r2 = s.process_file(root / test.names[1], test.names[1])
        assert r1.reason == r2.reason == "no_candidate"
        assert s._last_speculation is not first and first._thread is not s._last_speculation._thread
    deadline = time.time() + 30
    while time.time() < deadline and first._thread.is_alive():
        time.sleep(0.01)
    assert not first._thread.is_alive() and np.isfinite(r2.timings["total"])
