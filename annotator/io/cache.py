"""The stages' caches, written one way: a result is kept with the key it was made from (a JSON-able value of
everything it depends on: settings, the inputs' keys or fingerprints), reused while the key is the same, made
again — never half-written: into a temporary, then renamed — when it differs or the cache is damaged."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TypeVar

import numpy as np

from annotator.errors import CACHE_ERRORS, warn
from annotator.io.atomic import atomic_dir, atomic_file, write_json

T = TypeVar("T")


def digest(key) -> str:
    """A short stable text for a JSON-able key."""
    return hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()


def files_key(files: Iterable[Path]) -> list:
    """What identifies model files on this machine (path, size, modification time): a retrained or replaced
    model gives another key, an untouched one the same."""
    return [[str(f.resolve()), f.stat().st_size, f.stat().st_mtime_ns] for f in sorted(files) if f.is_file()]


class Damaged(ValueError):
    """Raised by a cache's ``load`` where the files read but fail its own check (the message says how)."""


def cached_dir(root: Path, key, load: Callable[[Path], T], build: Callable[[Path], None], kind: str, what: str,
               again: str = "making it again", index: str = "index.json", force: bool = False) -> T:
    """A stage's folder of results: ``load(root)`` where ``root/index`` records ``key`` (its "key" entry); else
    ``build(tmp)`` writes the artefacts into a temporary folder — and ``index`` with the key and more, or the key
    is written there after it — and the folder is renamed into place with a manifest of ``kind`` (``force``: over a
    folder ``kind`` did not write). A damaged cache is made again with a warning naming ``what`` and ``again``."""
    if (root / index).is_file():
        try:
            if json.loads((root / index).read_text()).get("key") == key:
                return load(root)
        except Damaged as e:
            warn(f"{root}: {e}; {again}")
        except CACHE_ERRORS:
            warn(f"{root}: corrupt {what} cache; {again}")
    with atomic_dir(root, kind, force) as tmp:
        build(tmp)
        if not (tmp / index).is_file():
            write_json(tmp / index, {"key": key})
    return load(root)


def load_npz(path: Path, key, load: Callable[[np.lib.npyio.NpzFile], T], what: str | None = None,
             again: str = "making it again") -> T | None:
    """``load(arrays)`` of the ``.npz`` at ``path`` where it holds ``digest(key)``; None where it is missing, made
    from another key, or damaged (then with a warning naming ``what``, where given)."""
    if not Path(path).is_file():
        return None
    try:
        with np.load(path) as saved:
            return load(saved) if str(saved["key"]) == digest(key) else None
    except CACHE_ERRORS:
        if what:
            warn(f"{path}: corrupt {what} cache; {again}")
        return None


def save_npz(path: Path, key, arrays: dict[str, np.ndarray]) -> None:
    """``arrays`` and ``digest(key)`` in one ``.npz``, written under a temporary name and renamed."""
    with atomic_file(path) as tmp:
        np.savez_compressed(tmp, key=np.array(digest(key)), **arrays)


def cached_npz(path: Path, key, load: Callable[[np.lib.npyio.NpzFile], T],
               build: Callable[[], tuple[T, dict[str, np.ndarray]]], what: str | None = None,
               again: str = "making it again") -> T:
    """A stage's result in one ``.npz`` file that holds its key (:func:`load_npz`); else ``build()`` gives the
    result and the arrays to keep (:func:`save_npz`)."""
    found = load_npz(path, key, load, what, again)
    if found is not None:
        return found
    result, arrays = build()
    save_npz(path, key, arrays)
    return result
