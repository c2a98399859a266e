"""The CI rule of tests/conftest.py: under CI=true a skip for a missing tool or package fails (test or
collection skips, importorskip included); ``platform:`` and ``no shared data:`` skips stay skips."""

from __future__ import annotations

from pathlib import Path

pytest_plugins = ["pytester"]

SUITE = """
import pytest

def test_missing_package():
    pytest.importorskip("ksapr_no_such_package")

@pytest.mark.skipif(True, reason="flatc not installed")
def test_missing_tool():
    pass

def test_platform():
    pytest.skip("platform: this CPU has no AVX-512 VNNI")

def test_no_data():
    pytest.skip("no shared data: not found")

def test_runs():
    pass
"""


def _run(pytester, monkeypatch, ci: str | None):
    pytester.makeconftest((Path(__file__).parent / "conftest.py").read_text())
    pytester.makepyfile(test_suite=SUITE, test_module_skip='import pytest\npytest.importorskip("ksapr_nope")\n')
    if ci is None:
        monkeypatch.delenv("CI", raising=False)
    else:
        monkeypatch.setenv("CI", ci)
    return pytester.runpytest_subprocess("-q", "-p", "no:cacheprovider", "--continue-on-collection-errors")


def test_ci_turns_tool_and_package_skips_into_failures(pytester, monkeypatch):
    r = _run(pytester, monkeypatch, "true")
    r.assert_outcomes(passed=1, failed=1, errors=2, skipped=2)  # errors: a setup skip and a module skip
    out = r.stdout.str()
    assert "ksapr_no_such_package" in out and "flatc not installed" in out and "ksapr_nope" in out


def test_without_ci_they_are_skips(pytester, monkeypatch):
    _run(pytester, monkeypatch, None).assert_outcomes(passed=1, skipped=5)
