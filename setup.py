"""Where armloop's packages live (everything else is in pyproject.toml).

The design card's folders install under one name: ``host/`` is ``armloop.host``,
``codegen/`` is ``armloop.codegen``, ``hil/`` is ``armloop.hil``; ``firmware/`` and
``examples/`` ship as package data (``armloop.firmware``, ``armloop.examples``), so an
installed armloop builds firmware and runs its examples from any directory.
``armloop`` itself is a namespace package: nothing else lands at the top of
site-packages. The list of subpackages is found, not kept by hand.
"""

from setuptools import find_packages, setup

CODE = {"host": "host", "codegen": "codegen", "hil": "hil"}
DATA = {"firmware": "firmware", "examples": "examples"}

packages = [f"armloop.{name}" for name in find_packages(include=[f"{d}*" for d in CODE])]
packages += [f"armloop.{name}" for name in DATA]
package_dir = {f"armloop.{name}": folder for name, folder in {**CODE, **DATA}.items()}

setup(
    packages=packages,
    package_dir=package_dir,
    package_data={
        "armloop.codegen": ["templates/*.j2"],
        "armloop.hil": ["rig/*.c", "rig/*.h"],
        "armloop.firmware": ["**/*.c", "**/*.h", "**/*.toml", "**/*.ini"],
        "armloop.examples": ["*.toml", "*.csv", "*.md"],
    },
)
