"""Where the files that ship with contour-twin are: machine and plant files, migrations.

In a checkout (or an editable install) they are the top-level folders ``machines/``,
``plants/`` and ``migrations/``. A wheel carries copies inside the packages (``setup.py`` puts
them into ``shared/_data/`` and ``twin_server/_data/`` at build time), so an installed
``twin-server`` or ``rt-controller`` finds them without the checkout.
"""

from __future__ import annotations

from pathlib import Path

from shared.errors import ConfigError

SHARED_DATA = Path(__file__).resolve().parent / "_data"
"""The wheel's copies of ``machines/`` and ``plants/``."""
CHECKOUT_ROOT = Path(__file__).resolve().parent.parent
"""The source tree's root, when running from a checkout."""


def data_dir(name: str, packaged_root: Path = SHARED_DATA) -> Path:
    """The shipped folder ``name`` (``machines``, ``plants``, ``migrations``): the packaged copy
    under ``packaged_root`` if there is one, else the checkout's."""
    packaged = packaged_root / name
    if packaged.is_dir():
        return packaged
    checkout = CHECKOUT_ROOT / name
    if checkout.is_dir():
        return checkout
    raise ConfigError(
        f"contour-twin's {name}/ folder is missing (looked in {packaged} and {checkout}): "
        "the installation is incomplete; reinstall the package"
    )


def shipped_file(kind: str, ref: str | Path) -> Path:
    """A machine or plant file by path, or by the name of a shipped one (``kind`` is
    ``machines`` or ``plants``): ``well_damped_ac_head`` is ``machines/well_damped_ac_head.toml``.
    A reference that names neither an existing file nor a shipped one raises
    :class:`ConfigError` listing the shipped names."""
    path = Path(ref)
    if path.is_file():
        return path
    text = str(ref)
    if "/" not in text and "\\" not in text:
        folder = data_dir(kind)
        candidate = folder / (text if text.endswith(".toml") else f"{text}.toml")
        if candidate.is_file():
            return candidate
        names = ", ".join(sorted(p.stem for p in folder.glob("*.toml")))
        raise ConfigError(f"no {kind[:-1]} file {text!r}: not a file, and not one of {names}")
    raise ConfigError(f"no {kind[:-1]} file {text!r}")


def default_machine_file() -> Path:
    """The documented well-damped AC-head machine."""
    return data_dir("machines") / "well_damped_ac_head.toml"


def default_plant_file() -> Path:
    """The mismatched plant of the demo."""
    return data_dir("plants") / "mismatch.toml"
