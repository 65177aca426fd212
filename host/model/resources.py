"""Where armloop finds what it ships and where it writes what it builds.

Shipped files (firmware C sources and board files, the rig's C sources, templates,
the example arms) are package data, found with :mod:`importlib.resources`, so an
installed armloop works from any directory. Builds go to the cache folder
(``$ARMLOOP_BUILD_DIR``, else ``$XDG_CACHE_HOME/armloop``, else ``~/.cache/armloop``)
or to the user's ``--out``; never into the installed package.
"""

from __future__ import annotations

import os
from importlib.resources import as_file, files
from pathlib import Path

from armloop.host.model.errors import ArmloopError


def package_path(package: str) -> Path:
    """The folder of an armloop package (code or data) on the file system."""
    resource = files(package)
    # Installed from a wheel or editable, armloop's packages are plain folders; as_file
    # is the documented way to get a real path and is a no-op for those.
    with as_file(resource) as path:
        return Path(path)


def firmware_dir() -> Path:
    """The firmware's C sources, board files and platformio.ini (``firmware/``)."""
    return package_path("armloop.firmware")


def examples_dir() -> Path:
    """The example arm descriptions (``examples/``)."""
    return package_path("armloop.examples")


def example(name: str) -> Path:
    """An example arm by file name (``seed_arm.toml``) or stem (``seed_arm``)."""
    stem = name.removesuffix(".toml")
    path = examples_dir() / f"{stem}.toml"
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in examples_dir().glob("*.toml")))
        raise ArmloopError(f"no example arm named {name!r}; the examples are: {known}")
    return path


def resolve_arm(text: str) -> str:
    """An ``ARM.toml`` argument as a path: the file if it exists, else the shipped example
    it names (``seed_arm``, ``six_joint_arm.toml`` or ``examples/seed_arm.toml``), else the
    text unchanged (loading it then reports the missing file)."""
    path = Path(text)
    if path.exists() or path.suffix not in ("", ".toml") or len(path.parts) > 2:
        return text
    if len(path.parts) == 2 and path.parts[0] != "examples":
        return text
    candidate = examples_dir() / f"{path.name.removesuffix('.toml')}.toml"
    return str(candidate) if candidate.is_file() else text


def cache_dir() -> Path:
    """The folder builds are cached in (created on first use by the builders)."""
    explicit = os.environ.get("ARMLOOP_BUILD_DIR")
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "armloop"
