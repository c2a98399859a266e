"""Where the benchmarks find the real data: ``$KSAPR_SHARED_DATA``, else ``../shared/data`` beside the
checkout (the same rule as the tests' ``shared_data`` fixture)."""

import os
from pathlib import Path

SHARED = Path(os.environ.get("KSAPR_SHARED_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
