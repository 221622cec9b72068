"""The prompts file: what a person tells ``annotate pair`` about the changed objects.

    {
      "objects": [
        {"id": 1, "kind": "appeared", "label": "red mug",
         "prompts": [{"frame": 12, "box": [x0, y0, x1, y1]},
                     {"frame": 40, "points": [[x, y], [x, y]], "labels": [1, 0]}]},
        {"id": 2, "kind": "disappeared", "recording": "reference",
         "prompts": [{"frame": 3, "box": [x0, y0, x1, y1], "points": [[x, y]], "labels": [1]}]}
      ],
      "remove": [7],
      "keep": [131],
      "no_change_frames": [100, 101]
    }

``kind`` is ``appeared`` (prompted in the query) or ``disappeared`` (prompted in the auxiliary
recording, or, with ``"recording": "reference"``, in the reference where no auxiliary frame sees
it). Frames are numbers of the recording as given (before any sampling); coordinates are pixels
of its frames as given (x right, y down). One prompt on one frame is enough: the object is
propagated to every frame where it stays visible; prompts on more frames correct it from there.
``remove`` drops objects by id (e.g. proposals); ``keep`` keeps proposals by id that a check after
their tracking rejected (labels.json lists each with its status, e.g. "rejected: not seen in the
reference"); ``no_change_frames`` are query frames whose label is empty whatever the objects say.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

from annotator.boxes import scaled
from annotator.errors import InputError

KINDS = {"appeared": "query", "disappeared": "auxiliary"}  # kind -> recording it is prompted in
RECORDINGS = ("query", "auxiliary", "reference")


@dataclass(frozen=True)
class FramePrompt:
    frame: int  # source frame number of the object's recording
    box: tuple[float, float, float, float] | None = None  # x0, y0, x1, y1 in source pixels
    points: tuple[tuple[float, float], ...] = ()
    labels: tuple[int, ...] = ()  # 1 = on the object, 0 = not

    def scaled(self, sx: float, sy: float) -> "FramePrompt":
        """The prompt with its box and clicks scaled (e.g. to a recording's working pixels: ``FrameSet.scale``)."""
        box = None if self.box is None else scaled(self.box, sx, sy)
        return FramePrompt(self.frame, box, tuple((x * sx, y * sy) for x, y in self.points), self.labels)


@dataclass(frozen=True)
class ObjectPrompt:
    id: int
    kind: str
    recording: str
    prompts: tuple[FramePrompt, ...]
    label: str = ""

    def key(self) -> str:
        """What the object's masks depend on, for its cache."""
        return json.dumps(asdict(self), sort_keys=True)


@dataclass
class Prompts:
    objects: list[ObjectPrompt] = field(default_factory=list)
    remove: set[int] = field(default_factory=set)
    keep: set[int] = field(default_factory=set)
    no_change_frames: set[int] = field(default_factory=set)


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _frame_prompt(entry, where: str, frames: int, size: tuple[int, int]) -> FramePrompt:
    if not isinstance(entry, dict):
        raise InputError(f"{where}: expected an object with 'frame' and a 'box' and/or 'points'")
    unknown = set(entry) - {"frame", "box", "points", "labels"}
    if unknown:
        raise InputError(f"{where}: unknown key(s) {sorted(unknown)}; use frame, box, points, labels")
    frame = entry.get("frame")
    if isinstance(frame, bool) or not isinstance(frame, int) or not 0 <= frame < frames:
        raise InputError(f"{where}: frame {frame!r} is not a frame of the recording (0..{frames - 1})")
    w, h = size
    box = entry.get("box")
    if box is not None:
        if not isinstance(box, list) or len(box) != 4:
            raise InputError(f"{where}: box must be [x0, y0, x1, y1]")
        x0, y0, x1, y1 = (_number(v, f"{where}.box") for v in box)
        if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
            raise InputError(f"{where}: box {box} is not inside the {w}x{h} frame with x0 < x1, y0 < y1")
        box = (x0, y0, x1, y1)
    points = entry.get("points", [])
    labels = entry.get("labels", [1] * len(points) if isinstance(points, list) else [])
    if not isinstance(points, list) or not all(isinstance(p, list) and len(p) == 2 for p in points):
        raise InputError(f"{where}: points must be [[x, y], ...]")
    if not isinstance(labels, list) or len(labels) != len(points) or any(v not in (0, 1) for v in labels):
        raise InputError(f"{where}: labels must be one 1 (on the object) or 0 (not) per point")
    pts = tuple((_number(x, f"{where}.points"), _number(y, f"{where}.points")) for x, y in points)
    for x, y in pts:
        if not (0 <= x < w and 0 <= y < h):
            raise InputError(f"{where}: point ({x:g}, {y:g}) is off the {w}x{h} frame")
    if box is None and 1 not in labels:
        raise InputError(f"{where}: give a box or at least one positive point (label 1)")
    return FramePrompt(frame, box, pts, tuple(int(v) for v in labels))


def load(path: Path, recordings: dict[str, tuple[int, tuple[int, int]]]) -> Prompts:
    """Read and check a prompts file against the recordings' (frame count, (width, height)) as given;
    every fault is a one-line error naming the entry."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: no such prompts file") from None
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: not a readable JSON prompts file ({e})") from None
    if not isinstance(data, dict) or set(data) - {"objects", "remove", "keep", "no_change_frames"}:
        raise InputError(f"{path}: expected an object with 'objects', 'remove', 'keep', 'no_change_frames'")
    entries = data.get("objects", [])
    if not isinstance(entries, list):
        raise InputError(f"{path}: 'objects' must be a list")
    out = Prompts()
    seen = set()
    for k, entry in enumerate(entries):
        where = f"{path}: objects[{k}]"
        if not isinstance(entry, dict):
            raise InputError(f"{where}: expected an object with id, kind and prompts")
        oid, kind = entry.get("id"), entry.get("kind")
        where = f"{path}: object {oid!r}"
        if isinstance(oid, bool) or not isinstance(oid, int) or not 1 <= oid <= 255:
            raise InputError(f"{where}: id must be an integer 1..255")
        if oid in seen:
            raise InputError(f"{where}: id given twice; give every object its own id")
        seen.add(oid)
        if kind not in KINDS:
            raise InputError(f"{where}: kind must be 'appeared' or 'disappeared', got {kind!r}")
        recording = entry.get("recording", KINDS[kind])
        allowed = ("query",) if kind == "appeared" else ("auxiliary", "reference")
        if recording not in allowed:
            raise InputError(f"{where}: a {kind} object is prompted in {' or '.join(allowed)}, not {recording!r}")
        if recording not in recordings:
            raise InputError(f"{where}: prompted in the {recording} recording, which this run does not have")
        frames, size = recordings[recording]
        prompts = entry.get("prompts")
        if not isinstance(prompts, list) or not prompts:
            raise InputError(f"{where}: needs a non-empty 'prompts' list")
        parsed = [_frame_prompt(p, f"{where} prompt {i}", frames, size) for i, p in enumerate(prompts)]
        if len({p.frame for p in parsed}) != len(parsed):
            raise InputError(f"{where}: two prompts on one frame; merge them into one")
        label = entry.get("label", "")
        out.objects.append(ObjectPrompt(oid, kind, recording, tuple(sorted(parsed, key=lambda p: p.frame)),
                                        label if isinstance(label, str) else str(label)))
    for key, target in (("remove", out.remove), ("keep", out.keep), ("no_change_frames", out.no_change_frames)):
        values = data.get(key, [])
        if not isinstance(values, list) or any(isinstance(v, bool) or not isinstance(v, int) for v in values):
            raise InputError(f"{path}: '{key}' must be a list of integers")
        target.update(values)
    both = sorted(out.remove & out.keep)
    if both:
        raise InputError(f"{path}: id(s) {both} are both in 'remove' and in 'keep'; give each in one of them")
    frames = recordings["query"][0]
    bad = sorted(f for f in out.no_change_frames if not 0 <= f < frames)
    if bad:
        raise InputError(f"{path}: no_change_frames {bad[:3]} are not query frames (0..{frames - 1})")
    return out


def dump(prompts: Prompts) -> dict:
    """The JSON form of ``prompts`` (what :func:`load` reads)."""
    def frame(p: FramePrompt) -> dict:
        d = {"frame": p.frame}
        if p.box is not None:
            d["box"] = [round(v, 2) for v in p.box]
        if p.points:
            d["points"] = [[round(x, 2), round(y, 2)] for x, y in p.points]
            d["labels"] = list(p.labels)
        return d

    return {"objects": [{"id": o.id, "kind": o.kind, "recording": o.recording, "label": o.label,
                         "prompts": [frame(p) for p in o.prompts]} for o in prompts.objects],
            "remove": sorted(prompts.remove), "keep": sorted(prompts.keep),
            "no_change_frames": sorted(prompts.no_change_frames)}
