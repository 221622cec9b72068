"""Write files and folders under a temporary name, then rename: a crash never leaves a
half-written result behind, and what was there before survives until the new one is complete.

A folder written by :func:`atomic_dir` carries a manifest (``.annotate-manifest.json``) that
lists every file in it and the kind of output it is. The tool replaces a folder only when that
manifest says the same kind of output wrote every file there; anything else (a user's folder, a
file someone added, another command's output) is refused unless the caller passes ``force``.
Temporaries are named after the process that made them, so a later run removes those that a
killed run left behind.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import threading
from pathlib import Path

import cv2
import numpy as np

from annotator.errors import CACHE_ERRORS, InputError, Terminated

MANIFEST = ".annotate-manifest.json"
_TOOL = "vscd-annotator"


def _files(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*") if not p.is_dir()} - {MANIFEST}


def write_manifest(folder: Path, kind: str) -> None:
    """Record that ``kind`` (e.g. "predict") wrote every file now in ``folder``."""
    write_json(Path(folder) / MANIFEST, {"written_by": _TOOL, "kind": kind, "files": sorted(_files(Path(folder)))})


def foreign_files(folder: Path, kind: str) -> list[str]:
    """Files in ``folder`` that an output of ``kind`` did not write (all of them without a manifest)."""
    folder = Path(folder)
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
        ours = set(manifest["files"]) if manifest.get("written_by") == _TOOL and manifest.get("kind") == kind else set()
    except CACHE_ERRORS:
        ours = set()
    return sorted(_files(folder) - ours)


def check_replaceable(path: Path, kind: str, force: bool = False) -> None:
    """Refuse to replace ``path`` unless it is absent, empty, or an output of ``kind`` (or ``force``)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{path}: is a file, not a folder; give a folder path for the output")
    if force or not path.is_dir():
        return
    foreign = foreign_files(path, kind)
    if foreign:
        raise InputError(f"{path}: holds {len(foreign)} file(s) that 'annotate {kind}' did not write (e.g. "
                         f"{foreign[0]}); give a new or empty folder, or add --force to replace it")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temporaries(final: Path) -> list[Path]:
    """Clear ``final``'s temporaries left by processes that no longer run (a killed earlier run):
    a half-written ``.tmp`` is removed; a ``.old`` (the previous result, moved aside just before the
    new one was renamed in) is put back when ``final`` is missing, else removed."""
    final = Path(final)
    cleared = []
    if not final.parent.is_dir():
        return cleared
    pattern = re.compile(rf"\.{re.escape(final.name)}\.(\d+)\.(tmp|old)(\..*)?")
    for p in final.parent.glob(f".{final.name}.*"):
        hit = pattern.fullmatch(p.name)
        if not hit or int(hit[1]) == os.getpid() or _alive(int(hit[1])):
            continue
        if hit[2] == "old" and not final.exists():
            p.rename(final)
        elif p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        cleared.append(p)
    return cleared


def _tmp_name(path: Path, tag: str = "tmp") -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.{tag}{path.suffix if tag == 'tmp' else ''}")


_terminated = threading.Event()


def terminate() -> None:
    """Record a SIGTERM and raise ``Terminated`` where the program is. Should that exception be swallowed (a
    signal handler also runs inside ``__del__`` methods, whose exceptions Python only prints), the record
    still stops the next result from being committed, and the CLI exits as terminated."""
    _terminated.set()
    raise Terminated()


def terminated() -> bool:
    return _terminated.is_set()


def _commit_allowed() -> None:
    if _terminated.is_set():
        raise Terminated()


@contextlib.contextmanager
def atomic_dir(final: Path, kind: str, force: bool = False):
    """Yield a temporary sibling folder; on success it replaces ``final`` and carries a manifest
    of ``kind``. An existing ``final`` that ``kind`` did not write is refused unless ``force``."""
    final = Path(final)
    check_replaceable(final, kind, force)
    final.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(final)
    tmp = final.with_name(f".{final.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()  # not mkdtemp: the folder gets the user's umask, not mode 0700
    try:
        yield tmp
        write_manifest(tmp, kind)
        _commit_allowed()
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if final.exists():
        old = _tmp_name(final, "old")
        shutil.rmtree(old, ignore_errors=True)
        final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        tmp.rename(final)


@contextlib.contextmanager
def atomic_file(path: Path):
    """Yield a temporary sibling path (same suffix) to write; on success it replaces ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_name(path)
    try:
        yield tmp
        _commit_allowed()
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def write_json(path: Path, obj) -> None:
    """JSON with NaN/inf refused (they are not JSON)."""
    text = json.dumps(obj, indent=1, allow_nan=False)
    with atomic_file(path) as tmp:
        tmp.write_text(text)


def write_image(path: Path, image: np.ndarray, params: list[int] | None = None) -> None:
    """Write an image with OpenCV (RGB input for 3-channel images)."""
    img = image[..., ::-1] if image.ndim == 3 else image
    with atomic_file(path) as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(img), params or []):
            raise OSError(f"could not write {path}")
