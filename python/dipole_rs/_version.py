"""Versions: the package's (single-sourced from Cargo.toml) and the shipped model's.

The one version number lives in ``Cargo.toml``; maturin copies it into the wheel's and the
sdist's metadata (``pyproject.toml`` declares ``dynamic = ["version"]``), and the package reads
it back from there, so the crate, the wheel and ``dipole_rs.__version__`` cannot disagree. The
patch network has a version of its own, ``model_version`` in ``models/card.json``, because the
ensemble is retrained on its own schedule.
"""

from __future__ import annotations

import json
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

__all__ = ["DISTRIBUTION", "UNKNOWN", "__version__", "model_version", "version_text"]

#: The distribution name on PyPI (what ``pip install`` takes).
DISTRIBUTION = "dipole-rs"
#: Reported when a version cannot be found (a PEP 440 version, so tools still parse it).
UNKNOWN = "0+unknown"

try:
    __version__ = version(DISTRIBUTION)
except PackageNotFoundError:  # imported from a source tree that was never installed
    __version__ = UNKNOWN


def _models_dir() -> Path:
    return Path(__file__).resolve().parent / "models"


def model_version(card_path=None):
    """The shipped patch ensemble's version (``model_version`` of its model card).

    Parameters
    ----------
    card_path : str or Path, optional
        The card to read (default: the package's ``models/card.json``).

    Returns
    -------
    str or None
        The version, e.g. ``"v4"``; None when the card is missing, unreadable or has no
        ``model_version`` string (the ensemble is optional: ``network=False`` runs without it).
    """
    path = Path(card_path) if card_path is not None else _models_dir() / "card.json"
    try:
        card = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):  # missing, unreadable, or not JSON
        return None
    value = card.get("model_version") if isinstance(card, dict) else None
    return value if isinstance(value, str) and value else None


def version_text(card_path=None) -> str:
    """One line naming the package version and the model version (``--version`` output).

    Parameters
    ----------
    card_path : str or Path, optional
        Model card to read (default: the shipped one).

    Returns
    -------
    str
        E.g. ``"dipole-rs 0.1.0 (model v4)"``; ``model unknown`` when the card has no version.
    """
    model = model_version(card_path)
    return f"{DISTRIBUTION} {__version__} (model {model if model is not None else 'unknown'})"
