"""The label folder: what ``annotate pair`` writes, what the generator writes as ground truth,
and what ``annotate score`` reads.

    labels.json             {"version", "source", "size": [W, H], "objects": {id: {...}},
                             "frames": [{"frame": i, "name": "000123", "objects": {id: pixels}}]}
    masks/000123.png        binary change mask of query frame 123 (0 / 255, 8-bit grey)
    instances/000123.png    palette PNG: pixel value = id of the changed object (0 = unchanged)

Frame numbers are indices into the query recording as given (before any sampling).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from annotator.errors import InputError
from annotator.io.atomic import atomic_file, write_image, write_json
from annotator.io.recording import fingerprint

LABELS_VERSION = 1
ROLE_OPTIONS = {"query": "query", "reference": "ref", "auxiliary": "aux"}  # a recording's command-line option


def frame_name(frame: int) -> str:
    return f"{frame:06d}"


def palette() -> list[int]:
    """256 distinct colours (0 black), golden-ratio hues: neighbouring ids look different."""
    import colorsys

    out = [0, 0, 0]
    for i in range(1, 256):
        r, g, b = colorsys.hsv_to_rgb((i * 0.618034) % 1.0, 0.65 + 0.35 * (i % 2), 0.95)
        out += [int(255 * r), int(255 * g), int(255 * b)]
    return out


class LabelWriter:
    """Writes one label folder frame by frame; ``labels.json`` is written last by ``close``."""

    def __init__(self, out_dir: Path, size: tuple[int, int], objects: dict[int, dict], source: str,
                 extra: dict | None = None):
        self.out = Path(out_dir)
        (self.out / "masks").mkdir(parents=True, exist_ok=True)
        (self.out / "instances").mkdir(parents=True, exist_ok=True)
        self.size, self.objects, self.source, self.extra = size, objects, source, extra or {}
        self.frames: list[dict] = []
        self._palette = palette()

    def add(self, frame: int, instances: np.ndarray, mask: np.ndarray | None = None,
            details: dict | None = None) -> None:
        """``instances``: (H, W) ids of changed objects (0 = none); ``mask`` defaults to ids > 0;
        ``details`` (how the frame was labelled) go into its labels.json entry."""
        if instances.shape[::-1] != tuple(self.size):
            raise ValueError(f"label of frame {frame} is {instances.shape[::-1]}, expected {self.size}")
        if instances.max(initial=0) > 255:
            raise ValueError("object ids in a label folder must be <= 255")
        ids = instances.astype(np.uint8)
        mask = ids > 0 if mask is None else mask.astype(bool)
        name = frame_name(frame)
        write_image(self.out / "masks" / f"{name}.png", mask.astype(np.uint8) * 255)
        img = Image.fromarray(ids, mode="P")
        img.putpalette(self._palette)
        path = self.out / "instances" / f"{name}.png"
        with atomic_file(path) as tmp:
            img.save(tmp)
        present, counts = np.unique(ids[ids > 0], return_counts=True)
        self.frames.append({"frame": int(frame), "name": name,
                            "objects": {str(int(i)): int(c) for i, c in zip(present, counts)}, **(details or {})})

    def close(self) -> Path:
        meta = {"version": LABELS_VERSION, "source": self.source, "size": list(self.size), **self.extra,
                "objects": {str(k): v for k, v in self.objects.items()},
                "frames": sorted(self.frames, key=lambda f: f["frame"])}
        write_json(self.out / "labels.json", meta)
        return self.out / "labels.json"


@dataclass
class LabelSet:
    """A label folder opened for reading."""

    root: Path
    size: tuple[int, int]
    objects: dict[int, dict]
    frames: list[int]
    source: str
    index: dict  # the whole labels.json (provenance, the recordings annotate pair labelled, ...)

    @classmethod
    def open(cls, root: Path) -> "LabelSet":
        root = Path(root)
        index = root / "labels.json"
        if not index.is_file():
            raise InputError(f"{root}: not a label folder (no labels.json); pass the folder that "
                             "'annotate pair' or 'annotate synth' (its gt/ folder) wrote")
        try:
            meta = json.loads(index.read_text())
            return cls(root, tuple(meta["size"]), {int(k): v for k, v in meta["objects"].items()},
                       [int(f["frame"]) for f in meta["frames"]], meta.get("source", ""), meta)
        except (ValueError, KeyError, TypeError) as e:
            raise InputError(f"{index}: malformed labels.json ({e}); regenerate the labels") from None

    def recording(self, role: str, given: Path | None = None, roots: Sequence[Path] = ()) -> Path:
        """The ``role`` recording ("query", "reference") these labels were made from: ``given`` on the command
        line, else the path labels.json names, read only where it lies in the folder that holds the labels folder
        (an ``annotate pair`` run) or under one of ``roots`` (``--recordings``): a labels folder from someone else
        could name any file the user can read. Either way its content must be the one the labels were made from
        (labels.json's fingerprint), so a recording replaced since is refused instead of paired with old masks."""
        named = self.index.get(role)
        if given is None:
            if not named:
                raise InputError(f"{self.root}: these labels name no {role} recording; pass it on the command line")
            path = Path(named) if Path(named).is_absolute() else self.root / named
            trusted = [self.root.resolve().parent, *(Path(r).resolve() for r in roots)]
            real = path.resolve()
            if not any(real == t or t in real.parents for t in trusted):
                raise InputError(f"{self.root / 'labels.json'}: names the {role} recording {named}, outside "
                                 f"{trusted[0]}; pass it on the command line (--{ROLE_OPTIONS[role]}), or allow the "
                                 "folder it is in with --recordings DIR")
        else:
            path = Path(given)
        if not path.exists():
            raise InputError(f"{path}: no such file or folder (the {role} recording of the labels in {self.root})")
        recorded = self.index.get(f"{role}_fingerprint")
        if recorded and fingerprint(path) != recorded:
            raise InputError(f"{path}: not the {role} recording the labels in {self.root} were made from (its "
                             "content differs: replaced since?); pass that recording, or label this one again")
        return path

    def mask(self, frame: int) -> np.ndarray:
        return self._read(self.root / "masks" / f"{frame_name(frame)}.png") > 0

    def instances(self, frame: int) -> np.ndarray:
        return self._read(self.root / "instances" / f"{frame_name(frame)}.png")

    def _read(self, path: Path) -> np.ndarray:
        try:
            arr = np.asarray(Image.open(path))
        except (OSError, ValueError):
            raise InputError(f"{path}: missing or unreadable label image; regenerate the labels") from None
        if arr.shape[::-1] != tuple(self.size):
            raise InputError(f"{path}: size {arr.shape[::-1]} differs from labels.json size {self.size}")
        return arr
