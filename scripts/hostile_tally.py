"""Run the hostile-input suite (tests/test_hostile.py) and print the figures the README quotes:
cases tried, typed errors, crashes, hangs, results lost (data loss), other wrong outcomes.

    python scripts/hostile_tally.py [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "tally.json"
        env = {**os.environ, "KSAPR_HOSTILE_TALLY": str(out)}
        r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(REPO / "tests/test_hostile.py")],
                           cwd=REPO, env=env, capture_output=True, text=True)  # fmt: skip
        rows = json.loads(out.read_text()) if out.is_file() else []
    kinds = Counter()
    for row in rows:
        o = row["outcome"]
        kinds["typed error" if o == "typed_error" else "ok" if o == "ok" else o.split(":")[0]] += 1
    per_class = Counter(row["class"] for row in rows)
    figures = {
        "cases": len(rows),
        "typed_errors": kinds["typed error"],
        "handled_as_promised": kinds["ok"],
        "crashes": kinds["crash"],
        "hangs": kinds["hang"],
        "results_lost": kinds["data loss"],
        "other_wrong": kinds["wrong"],
        "per_class": dict(per_class),
        "pytest_exit": r.returncode,
    }
    if a.json:
        print(json.dumps(figures))
    else:
        print(f"{figures['cases']} cases: {figures['typed_errors']} typed errors (exit 2, one line), "
              f"{figures['handled_as_promised']} handled as promised (bad frame → bad_image, output replaced only "
              f"when ours, …); crashes {figures['crashes']}, hangs {figures['hangs']}, results lost "
              f"{figures['results_lost']}, other wrong {figures['other_wrong']}")  # fmt: skip
        print("per class: " + ", ".join(f"{k} {v}" for k, v in sorted(per_class.items())))
        if r.returncode:
            print(r.stdout[-3000:])
    return 0 if r.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
