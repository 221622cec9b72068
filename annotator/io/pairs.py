"""Generated pairs on disk: finding them and reading their meta.json."""

from __future__ import annotations

import json
from pathlib import Path

from annotator.errors import InputError


def find_pairs(folder: Path) -> list[Path]:
    """The generated pairs in ``folder`` (or ``folder`` itself when it is one)."""
    folder = Path(folder)
    if (folder / "meta.json").is_file():
        return [folder]
    pairs = sorted(p.parent for p in folder.glob("*/meta.json"))
    if not pairs:
        raise InputError(f"{folder}: no generated pairs (no */meta.json); run 'annotate synth' first")
    return pairs


def read_meta(pair: Path) -> dict:
    """A generated pair's meta.json (a one-line error when it is missing or malformed)."""
    path = Path(pair) / "meta.json"
    try:
        meta = json.loads(path.read_text())
        meta["recordings"]["query"]["path"]
        return meta
    except FileNotFoundError:
        raise InputError(f"{path}: missing; pass a folder written by 'annotate synth'") from None
    except (ValueError, KeyError, TypeError) as e:
        raise InputError(f"{path}: malformed meta.json ({type(e).__name__}: {e}); regenerate the pair") from None
