"""Run the bundle's own C# ``.ksdb`` reader under mono, independently of the Python checks.

``ksapr-export unity --verify`` reports its verdict as ``device_reader``: ``"ok"``, the C# error
text (``"checksum: .ksdb: poses checksum mismatch; …"``), or ``"unavailable: …"`` when mono or its
C# compiler is not installed (Debian: ``mono-mcs mono-runtime``).
"""

from __future__ import annotations

import hashlib
import shutil
import subprocess
import tempfile
from pathlib import Path

HERE = Path(__file__).parent
VERIFY_SRC = HERE / "device_check" / "KsAprVerify.cs"
_CACHE = Path(tempfile.gettempdir()) / "ksapr-device-check"


def mono_tools() -> tuple[str | None, str | None]:
    return shutil.which("mcs"), shutil.which("mono")


def compile_reader(reader_cs: Path) -> Path:
    """KsAprVerify.exe built from ``reader_cs`` (cached by the sources' hash); raises RuntimeError."""
    mcs, _ = mono_tools()
    if mcs is None:
        raise RuntimeError("mcs (Debian mono-mcs) is not installed")
    h = hashlib.sha256(reader_cs.read_bytes() + VERIFY_SRC.read_bytes()).hexdigest()[:16]
    exe = _CACHE / f"verify-{h}.exe"
    if exe.is_file():
        return exe
    _CACHE.mkdir(parents=True, exist_ok=True)
    tmp = exe.with_suffix(f".{id(exe)}.tmp")
    r = subprocess.run([mcs, "-nologo", f"-out:{tmp}", str(VERIFY_SRC), str(reader_cs)], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"the bundle's KsAprDatabase.cs does not compile: {(r.stdout + r.stderr).strip()[:300]}")
    tmp.replace(exe)
    return exe


def device_reader_verdict(database: Path, reader_cs: Path, timeout: float = 120) -> str:
    """``"ok"``, the C# reader's error text, or ``"unavailable: reason"``."""
    mcs, mono = mono_tools()
    if mcs is None or mono is None:
        return "unavailable: mono is not installed (apt-get install mono-mcs mono-runtime)"
    try:
        exe = compile_reader(reader_cs)
    except RuntimeError as e:
        return f"error: {e}"
    try:
        r = subprocess.run([mono, str(exe), str(database)], capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return f"error: the C# reader did not finish within {timeout:g} s"
    out = (r.stdout.strip() or r.stderr.strip() or f"exit {r.returncode}").splitlines()
    if r.returncode == 0 and out == ["ok"]:
        return "ok"
    return out[-1] if r.returncode == 3 else f"error: C# reader crashed (exit {r.returncode}): {' '.join(out)[-300:]}"
