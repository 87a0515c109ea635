"""The tests mirror the package tree: every folder of tests under ``tests/<package>/`` is named
after a folder of the source (a package, or the dashboard's assets), so a module's tests are
found where it lives."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("twin_server", "rt_controller", "shared")


def _test_folders() -> list[Path]:
    return sorted(
        d
        for pkg in PACKAGES
        for d in (ROOT / "tests" / pkg).rglob("*")
        if d.is_dir() and d.name != "__pycache__" and any(d.glob("test_*.py"))
    )


@pytest.mark.parametrize("folder", _test_folders(), ids=lambda d: str(d.relative_to(ROOT)))
def test_every_test_folder_is_a_source_folder(folder: Path) -> None:
    source = ROOT / folder.relative_to(ROOT / "tests")
    assert source.is_dir(), f"{folder} mirrors no source folder ({source} does not exist)"


def test_the_mirror_check_finds_the_folders() -> None:
    found = {str(d.relative_to(ROOT / "tests")) for d in _test_folders()}
    assert {"twin_server/api", "twin_server/fleet", "rt_controller/ads"} <= found
