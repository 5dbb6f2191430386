"""The test extras fail loudly when missing (tests/extras.py), instead of skipping silently."""

from pathlib import Path

import pytest

import extras


def test_no_test_skips_a_missing_extra_silently():
    here = Path(__file__).parent
    offenders = [p.name for p in here.rglob("*.py") if p.name not in ("extras.py", "test_extras.py") and "importorskip" in p.read_text()]
    assert not offenders, f"use extras.require instead of pytest.importorskip in {offenders}"


def test_the_extras_are_read_from_pyproject():
    assert set(extras.test_extras()) >= {"galsim", "matplotlib", "dask_jobqueue"}


def test_missing_extra_fails_in_ci(monkeypatch):
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match=r"'no_such_extra'.*pip install '.\[test\]'.*CI is set"):
        extras.require("no_such_extra")


def test_missing_extra_fails_when_the_other_extras_are_installed(monkeypatch):
    monkeypatch.delenv("CI", raising=False)
    monkeypatch.delenv("SHERA_REQUIRE_EXTRAS", raising=False)
    monkeypatch.setattr(extras, "test_extras", lambda: ["no_such_extra", "pytest"])
    with pytest.raises(pytest.fail.Exception, match=r"other test extras \(pytest\) are installed"):
        extras.require("no_such_extra")


def test_missing_extra_skips_only_without_ci_and_extras(monkeypatch):
    monkeypatch.delenv("CI", raising=False)
    monkeypatch.delenv("SHERA_REQUIRE_EXTRAS", raising=False)
    monkeypatch.setattr(extras, "test_extras", lambda: ["no_such_extra", "no_such_extra_2"])
    with pytest.raises(pytest.skip.Exception, match="no test extra is installed"):
        extras.require("no_such_extra")
    monkeypatch.setenv("SHERA_REQUIRE_EXTRAS", "1")
    with pytest.raises(pytest.fail.Exception, match="SHERA_REQUIRE_EXTRAS=1"):
        extras.require("no_such_extra")


def test_present_extra_is_returned():
    assert extras.require("pytest") is pytest
