"""Pose-based retrieval (paper Algorithm 1): grid index vs the literal Python loop, one run.

    python benchmarks/bench_retrieval.py [--json]

Cases: the real KingsCollege training set (1 220 poses, the paper's timing case; queries = DFNet's
real test predictions, tiled) when ../shared/data is present, and 1 000 000 synthetic poses.
Reports µs/query for the batched and the single-query API and the speed-up over the literal loop
(timed on a subset of the same queries; the results are checked equal on that subset).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from shared_data import SHARED

from ksapr.posefile import read_poses
from ksapr.runtime.retrieval import PoseRetriever, retrieve_literal


def best_of(fn, repeat=5):
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def run_case(name, db_t, db_q, q_t, q_q, d_th, n_literal):
    t0 = time.perf_counter()
    r = PoseRetriever(db_t, db_q, d_th)
    build_ms = 1e3 * (time.perf_counter() - t0)
    batch_s = best_of(lambda: r.query_batch(q_t, q_q))
    n_single = min(len(q_t), 2000)
    single_s = best_of(lambda: [r.query(q_t[i], q_q[i]) for i in range(n_single)], 3)
    lit_idx = np.arange(n_literal)
    t0 = time.perf_counter()
    lit = [retrieve_literal(db_t, db_q, q_t[i], q_q[i], d_th) for i in lit_idx]
    literal_s = time.perf_counter() - t0
    fast = r.query_batch(q_t[lit_idx], q_q[lit_idx])
    assert np.array_equal(fast, lit), "fast index disagrees with the literal algorithm"
    res = r.query_batch(q_t, q_q)
    out = {
        "case": name,
        "db_size": len(db_t),
        "queries": len(q_t),
        "d_th": d_th,
        "build_ms": build_ms,
        "batch_us_per_query": 1e6 * batch_s / len(q_t),
        "single_us_per_query": 1e6 * single_s / n_single,
        "literal_us_per_query": 1e6 * literal_s / n_literal,
        "found_ratio": float((res >= 0).mean()),
    }
    out["speedup_batch_vs_literal"] = out["literal_us_per_query"] / out["batch_us_per_query"]
    out["speedup_single_vs_literal"] = out["literal_us_per_query"] / out["single_us_per_query"]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    results = []
    kings = SHARED / "hr-apr" / "DFNet" / "Cambridge" / "KingsCollege"
    if Path(f"{kings}_train_gt.txt").is_file():
        train = read_poses(f"{kings}_train_gt.txt")
        pred = read_poses(f"{kings}_predict.txt")
        reps = 30
        results.append(
            run_case(
                "KingsCollege (real, 1 220 poses)",
                train.t,
                train.q,
                np.tile(pred.t, (reps, 1)),
                np.tile(pred.q, (reps, 1)),
                1.5,
                len(pred),
            )
        )
    else:
        print("note: ../shared/data absent; KingsCollege case skipped", file=sys.stderr)
    n = 1_000_000
    db_t = rng.uniform([0, 0, 0], [400, 400, 10], (n, 3))
    db_q = rng.normal(size=(n, 4))
    db_q /= np.linalg.norm(db_q, axis=1, keepdims=True)
    qi = rng.integers(0, n, 20000)
    q_t = db_t[qi] + rng.normal(scale=1.0, size=(len(qi), 3))
    q_q = db_q[qi] + rng.normal(scale=0.05, size=(len(qi), 4))
    results.append(run_case("synthetic (1 000 000 poses)", db_t, db_q, q_t, q_q, 1.5, 5))
    if args.json:
        print(json.dumps(results, indent=1))
        return
    print(
        f"{'case':<34}{'build ms':>9}{'batch µs/q':>12}{'single µs/q':>12}{'literal µs/q':>14}"
        f"{'speed-up (batch)':>18}{'found':>7}"
    )
    for r in results:
        print(
            f"{r['case']:<34}{r['build_ms']:>9.1f}{r['batch_us_per_query']:>12.2f}"
            f"{r['single_us_per_query']:>12.1f}{r['literal_us_per_query']:>14.0f}"
            f"{r['speedup_batch_vs_literal']:>17.0f}x{r['found_ratio']:>7.2f}"
        )
    print("targets: ≤ 10 µs/query on KingsCollege, ≤ 50 µs/query on 1e6 poses (batched API); paper: 1–2 ms")


if __name__ == "__main__":
    main()
