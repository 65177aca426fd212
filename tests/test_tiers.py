"""The tool tiers: markers are declared (strict), and a tier whose requirements are missing
skips its tests, before their fixtures, with a reason that names what to install."""

from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

import pytest

from tests.conftest import TIERS

PYTEST_INI = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text()
                           )["tool"]["pytest"]["ini_options"]


@pytest.fixture
def inner(pytester: pytest.Pytester) -> pytest.Pytester:
    """A test folder with the project's markers and addopts and the tier hook."""
    markers = ", ".join(f'"{m}"' for m in PYTEST_INI["markers"])
    pytester.makepyprojecttoml(f'[tool.pytest.ini_options]\naddopts = "{PYTEST_INI["addopts"]}"\n'
                               f"markers = [{markers}]\n")
    pytester.makeconftest("from tests.conftest import pytest_collection_modifyitems"
                          "  # noqa: F401\n")
    return pytester


def test_every_tier_is_a_declared_marker():
    declared = {m.split(":")[0] for m in PYTEST_INI["markers"]}
    assert set(TIERS) <= declared and "slow" in declared
    assert "--strict-markers" in PYTEST_INI["addopts"].split()


def test_an_unknown_marker_is_an_error(inner):
    inner.makepyfile("import pytest\n\n@pytest.mark.nativ\ndef test_typo():\n    pass\n")
    result = inner.runpytest()
    assert result.ret == pytest.ExitCode.INTERRUPTED
    result.stdout.fnmatch_lines(["*'nativ' not found in `markers` configuration option*"])


def test_a_missing_compiler_skips_before_the_fixtures_with_the_package(inner, monkeypatch,
                                                                      tmp_path):
    inner.makepyfile("""
        import pytest

        @pytest.fixture
        def built():
            raise AssertionError("a skipped tier builds nothing")

        @pytest.mark.native
        def test_c(built):
            pass

        @pytest.mark.simavr
        def test_chip(built):
            pass

        def test_python():
            pass
    """)
    monkeypatch.setenv("PATH", str(tmp_path / "nothing-here"))
    result = inner.runpytest("-rs")
    result.assert_outcomes(passed=1, skipped=2)
    result.stdout.fnmatch_lines([
        "SKIPPED * test_a_missing_compiler*.py:*: native tier: gcc missing (apt install gcc)",
        "SKIPPED * test_a_missing_compiler*.py:*: simavr tier: avr-gcc missing (apt install "
        "gcc-avr avr-libc); gcc missing (apt install gcc); avrdude missing (apt install "
        "simavr libsimavr-dev libelf-dev avrdude)",
    ])


def test_board_tier_needs_the_port(inner, monkeypatch):
    inner.makepyfile("""
        import pytest

        @pytest.mark.parametrize("target", ["native", pytest.param("serial",
                                                                   marks=pytest.mark.board)])
        def test_target(target):
            pass
    """)
    monkeypatch.delenv("ARMLOOP_TEST_PORT", raising=False)
    result = inner.runpytest("-rs")
    result.assert_outcomes(passed=1, skipped=1)
    result.stdout.fnmatch_lines(
        ["SKIPPED * board tier: ARMLOOP_TEST_PORT missing (set "
         "ARMLOOP_TEST_PORT=/dev/ttyACM0 to a real board's port)"])
    monkeypatch.setenv("ARMLOOP_TEST_PORT", "/dev/ttyACM0")
    inner.runpytest().assert_outcomes(passed=2)


def test_a_tier_is_checked_once_per_run(inner, monkeypatch):
    looked_up = []

    def which(name, *args, **kwargs):
        looked_up.append(name)
        return None

    monkeypatch.setattr(shutil, "which", which)
    inner.makepyfile("import pytest\n\npytestmark = pytest.mark.native\n\n" + "".join(
        f"def test_{k}():\n    pass\n\n" for k in range(5)))
    inner.runpytest().assert_outcomes(skipped=5)
    assert looked_up == ["gcc"]
