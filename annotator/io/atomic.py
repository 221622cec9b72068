"""Write files and folders under a temporary name, then rename: a crash never leaves a
half-written result behind, and what was there before survives until the new one is complete.

A folder written by :func:`atomic_dir` carries a manifest (``.annotate-manifest.json``) that
lists every file in it and the kind of output it is; a folder a command shares with the user's own
files (``annotate pair --out``) carries one that lists the entries the command writes there
(:func:`claim_entries`). The tool replaces a folder only when that
manifest says the same kind of output wrote every file there; anything else (a user's folder, a
file someone added, another command's output) is refused unless the caller passes ``force``.
Temporaries are named after the process that made them, so a later run removes those that a
killed run left behind.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import threading
from pathlib import Path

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
    manifest = _read_manifest(folder) or {}
    ours = manifest.get("files") if manifest.get("kind") == kind else None
    return sorted(_files(folder) - set(ours or []))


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


def _read_manifest(folder: Path) -> dict | None:
    try:
        manifest = json.loads((Path(folder) / MANIFEST).read_text())
    except CACHE_ERRORS:
        return None
    return manifest if isinstance(manifest, dict) and manifest.get("written_by") == _TOOL else None


def claim_entries(folder: Path, kind: str, entries: list[str], force: bool = False) -> None:
    """Before ``kind`` writes ``entries`` (names directly in ``folder``: e.g. ``annotate pair``'s review.rrd,
    summary.json, labels/, work/) into a folder it may share with the user's own files: refuse when the folder is
    another command's output, or when an entry is already there and this kind's manifest does not list it (the
    user's own summary.json), unless ``force``; then record the entries in the folder's manifest, so that a rerun
    (also after a kill) may replace them, and the user's other files stay as they are."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"{folder}: is a file, not a folder; give a folder path for the output")
    manifest = _read_manifest(folder) or {}
    ours = manifest.get("entries") if manifest.get("kind") == kind else None
    if not force and manifest and ours is None:
        raise InputError(f"{folder}: holds the output of 'annotate {manifest.get('kind')}'; give 'annotate {kind}' "
                         "a new or empty folder, or add --force to write into it")
    if not force:
        foreign = [e for e in entries if (folder / e).exists() and e not in (ours or [])]
        if foreign:
            raise InputError(f"{folder}: {foreign[0]} is not an earlier output of 'annotate {kind}' and would be "
                             "replaced; move it away or give another folder, or add --force to replace it")
    folder.mkdir(parents=True, exist_ok=True)
    write_json(folder / MANIFEST, {"written_by": _TOOL, "kind": kind,
                                   "entries": sorted(set(entries) | set(ours or []))})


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


_TEMPORARY = re.compile(r"\.(.+)\.\d+\.(tmp|old)(\..*)?")
FULL_BELOW = 1 << 20
"""Free bytes under which a failed write is taken for a full disk (numpy and libpng report a short write
without ENOSPC)."""


def final_path(path: Path | str) -> Path:
    """The path a user knows for a path inside this module's temporaries (``.labels.123.tmp/masks/x.png`` →
    ``labels/masks/x.png``): what an error message names."""
    return Path(*(hit[1] if (hit := _TEMPORARY.fullmatch(part)) else part for part in Path(path).parts))


def mount_point(path: Path | str) -> Path:
    """The mount point of the file system that holds ``path`` (or would hold it)."""
    p = Path(os.path.abspath(path))
    while not p.exists() or (not os.path.ismount(p) and p != p.parent):
        p = p.parent
    return p


def disk_full_error(e: OSError, path: Path | str) -> OSError:
    """``e``, raised while writing ``path``, as the user should hear it: ENOSPC naming the final path where the
    disk is full (whatever errno the writer gave), else ``e`` itself."""
    full = e.errno == errno.ENOSPC
    if not full:
        with contextlib.suppress(OSError):
            full = shutil.disk_usage(mount_point(path)).free < FULL_BELOW
    if not full:
        return e
    why = e.strerror if e.errno == errno.ENOSPC and e.strerror else os.strerror(errno.ENOSPC)
    return OSError(errno.ENOSPC, why, str(final_path(e.filename or path)))


_terminated = threading.Event()


def terminate() -> None:
    """Record a SIGTERM and raise ``Terminated`` where the program is. Should that exception be swallowed (a
    signal handler also runs inside ``__del__`` methods, whose exceptions Python only prints), the record
    still stops the next result from being committed, and the CLI exits as terminated."""
    _terminated.set()
    raise Terminated()


def terminated() -> bool:
    return _terminated.is_set()


_recording_interruption = threading.local()


@contextlib.contextmanager
def recording_interruption():
    """Let the block commit what a command writes of its own interruption (``batch pair``'s table of the pairs
    that finished) after a SIGTERM, which otherwise stops every commit."""
    _recording_interruption.on = True
    try:
        yield
    finally:
        _recording_interruption.on = False


def _commit_allowed() -> None:
    if _terminated.is_set() and not getattr(_recording_interruption, "on", False):
        raise Terminated()


@contextlib.contextmanager
def _discarded_on_error(final: Path, discard):
    """Run ``discard`` (remove the temporary) when the block fails, and re-raise; a failed write as the user should
    hear it (``disk_full_error``, judged before the clean-up frees the space)."""
    try:
        yield
    except OSError as e:
        error = disk_full_error(e, final)
        discard()
        raise error from None
    except BaseException:
        discard()
        raise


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
    with _discarded_on_error(final, lambda: shutil.rmtree(tmp, ignore_errors=True)):
        yield tmp
        write_manifest(tmp, kind)
        _commit_allowed()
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
    with _discarded_on_error(path, lambda: tmp.unlink(missing_ok=True)):
        yield tmp
        _commit_allowed()
    os.replace(tmp, path)


def write_json(path: Path, obj) -> None:
    """JSON with NaN/inf refused (they are not JSON)."""
    text = json.dumps(obj, indent=1, allow_nan=False)
    with atomic_file(path) as tmp:
        tmp.write_text(text)


def write_image(path: Path, image, params: list[int] | None = None) -> None:
    """Write an image (a numpy array) with OpenCV (RGB input for 3-channel images)."""
    import cv2  # here, not at the top: the command line's parser imports this module
    import numpy as np

    img = image[..., ::-1] if image.ndim == 3 else image
    ok, encoded = cv2.imencode(Path(path).suffix, np.ascontiguousarray(img), params or [])
    if not ok:
        raise ValueError(f"{path}: OpenCV cannot encode this image as {Path(path).suffix}")
    with atomic_file(path) as tmp:  # written by Python: a full disk raises ENOSPC (libpng only prints a line)
        tmp.write_bytes(encoded.tobytes())
