"""Top-view trajectory plot like the paper's Fig. 6, drawn with OpenCV (no plotting dependency)."""

from __future__ import annotations

import itertools

import cv2
import numpy as np

GREEN, BLUE, RED, GRAY = (60, 170, 60), (220, 120, 30), (40, 40, 220), (150, 150, 150)


def trajectory_plot(path, room_size, train_t, test_gt_t, pred_t, keyframe, title="") -> None:
    """x (east) to the right, z (north) up; metres → pixels.  BGR colours: training green, ground
    truth of the test frames grey, keyframes' predicted positions blue, filtered frames' red."""
    w, _, d = room_size
    s, m = 90, 50
    W, H = int(w * s) + 2 * m, int(d * s) + 2 * m + 40
    img = np.full((H, W, 3), 255, np.uint8)

    def px(p):
        return int(m + np.clip(p[0], -0.5, w + 0.5) * s), int(H - 40 - m - np.clip(p[2], -0.5, d + 0.5) * s)

    cv2.rectangle(img, px((0, 0, 0)), px((w, 0, d)), (0, 0, 0), 2)
    for p in train_t:
        cv2.circle(img, px(p), 2, GREEN, -1, cv2.LINE_AA)
    for a, b in itertools.pairwise(test_gt_t):
        if np.linalg.norm(a - b) < 0.5:
            cv2.line(img, px(a), px(b), GRAY, 1, cv2.LINE_AA)
    for p, k in zip(pred_t, keyframe):
        if not k:
            cv2.drawMarker(img, px(p), RED, cv2.MARKER_TILTED_CROSS, 7, 1, cv2.LINE_AA)
    for p, k in zip(pred_t, keyframe):
        if k:
            cv2.circle(img, px(p), 3, BLUE, -1, cv2.LINE_AA)
    y = H - 18
    for label, col, x in (
        ("training", GREEN, 10),
        ("test ground truth", GRAY, 110),
        ("keyframes (pred.)", BLUE, 270),
        ("filtered (pred.)", RED, 430),
    ):
        cv2.circle(img, (x + 5, y - 4), 5, col, -1)
        cv2.putText(img, label, (x + 14, y), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    if title:
        cv2.putText(img, title, (m, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    _ok, buf = cv2.imencode(".png", img)
    from ksapr.io import atomic_write_bytes

    atomic_write_bytes(path, buf.tobytes())
