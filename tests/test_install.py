"""The installed package works outside the checkout.

Builds the wheel, installs it into a fresh virtual environment and, from an empty
temporary folder, runs the commands a new user starts with on the shipped examples.
The wheel must hold everything those need (templates, firmware and rig C, board files,
examples) and put nothing but ``armloop`` at the top of site-packages.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """A fresh venv with the wheel built from this checkout installed; its bin folder."""
    base = tmp_path_factory.mktemp("install")
    # Built from a copy: setuptools writes build/ and *.egg-info beside the sources.
    source = base / "source"
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(
        ".git", ".venv", "build", "out", "*.egg-info", "__pycache__", ".*_cache", ".hypothesis"))
    wheels = base / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels),
                   str(source)], check=True, cwd=base)
    (wheel,) = wheels.glob("armloop-*.whl")
    env_dir = base / "venv"
    venv.create(env_dir, with_pip=True)
    subprocess.run([str(env_dir / "bin" / "python"), "-m", "pip", "install", "-q", str(wheel)],
                   check=True, cwd=base)
    return env_dir / "bin"


def _run(bin_dir: Path, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["ARMLOOP_BUILD_DIR"] = str(cwd / "cache")
    return subprocess.run([str(bin_dir / "armloop"), *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


def test_only_armloop_at_the_top_of_site_packages(installed):
    out = subprocess.run([str(installed / "python"), "-m", "pip", "show", "-f", "armloop"],
                         check=True, capture_output=True, text=True).stdout
    files = out.split("Files:", 1)[1].split()
    top = {f.split("/")[0] for f in files if not f.startswith("..")}
    assert top == {"armloop", next(t for t in top if t.endswith(".dist-info"))}
    for shipped in ("armloop/codegen/templates/armloop_control.c.j2",
                    "armloop/firmware/src/runtime/isr.c", "armloop/firmware/boards/uno.toml",
                    "armloop/hil/rig/rig.c", "armloop/examples/seed_arm.toml"):
        assert any(f.startswith(shipped.rsplit("/", 1)[0]) for f in files), shipped


def test_seed_check_and_generate_from_any_folder(installed, tmp_path):
    r = _run(installed, tmp_path, "seed-check")
    assert r.returncode == 0, r.stderr
    assert "129 of 129 seed figures reproduced" in r.stdout
    r = _run(installed, tmp_path, "generate", "seed_arm", "--out", "gen")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "gen" / "armloop_control.c").is_file()


@pytest.mark.avr
@pytest.mark.native
def test_build_and_native_hil_from_any_folder(installed, tmp_path):
    r = _run(installed, tmp_path, "build", "seed_arm", "--board", "uno", "--out", "fw")
    assert r.returncode == 0, r.stderr
    assert list((tmp_path / "fw").glob("*.hex"))
    r = _run(installed, tmp_path, "hil", "seed_arm", "--target", "native", "--vectors", "1000")
    assert r.returncode == 0, r.stderr + r.stdout
    # nothing was written into the installed package
    site = next((installed.parent / "lib").glob("python*/site-packages"))
    assert not list((site / "armloop").rglob("*.elf"))
    assert not (site / "armloop" / "build").exists()
