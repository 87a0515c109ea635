"""Build hook: the wheel carries the shipped data folders inside its packages.

Everything else is in pyproject.toml. ``machines/`` and ``plants/`` are copied into
``shared/_data/`` and ``migrations/`` (with ``alembic.ini``'s script location) into
``twin_server/_data/``, where :mod:`shared.resources` finds them in an installed package. A
checkout keeps using the top-level folders (the ``_data`` folders exist only in build output).
"""

from __future__ import annotations

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
DATA = {"machines": "shared", "plants": "shared", "migrations": "twin_server"}
"""Top-level folder -> the package whose ``_data/`` carries it in the wheel."""


class BuildPyWithData(build_py):
    """``build_py`` that also copies the shipped data folders into the build tree."""

    def run(self) -> None:
        super().run()
        if self.editable_mode:  # an editable install reads the checkout's folders directly
            return
        for folder, package in DATA.items():
            target = Path(self.build_lib) / package / "_data" / folder
            shutil.rmtree(target, ignore_errors=True)
            shutil.copytree(
                ROOT / folder, target, ignore=shutil.ignore_patterns("__pycache__", "*.pyc")
            )


setup(cmdclass={"build_py": BuildPyWithData})
