"""Object tracks and where they come from.

An :class:`ObjectTrack` is one changed object's masks along the recording it was found in
(appeared: the query; disappeared: the auxiliary or the reference recording), at the working
resolution. A **mask source** makes tracks; the label stage only reads them, so the same union
code runs on exact ground truth (evaluation, ``pipelines/synthetic``), on prompts propagated by
the segmenter (``annotate pair``) and, later, on automatic proposals.
"""

from __future__ import annotations

import json
from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator, Mapping, MutableMapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from annotator.boxes import box_of
from annotator.ingest import FrameSet
from annotator.io.cache import load_npz, save_npz


class BoxedMasks(MutableMapping[int, np.ndarray]):
    """Frame -> (H, W) bool mask, each kept as the part inside its box and given back whole: a track holds a
    mask for every frame its object is on, and whole frames would make the job's memory grow with the
    recording's length (a 640x480 mask is 300 KB, its box a small part of it on most frames)."""

    def __init__(self, masks: Mapping[int, np.ndarray] | Iterable[tuple[int, np.ndarray]] = ()):
        self._parts: dict[int, tuple[tuple[int, int], int, int, np.ndarray]] = {}
        self.update(masks)

    def __setitem__(self, frame: int, mask: np.ndarray) -> None:
        mask = np.asarray(mask, bool)
        x0, y0, x1, y1 = (int(v) for v in box_of(mask) or (0, 0, 0, 0))
        self._parts[int(frame)] = (mask.shape, y0, x0, mask[y0:y1, x0:x1].copy())

    def __getitem__(self, frame: int) -> np.ndarray:
        shape, y0, x0, part = self._parts[frame]
        mask = np.zeros(shape, bool)
        mask[y0:y0 + part.shape[0], x0:x0 + part.shape[1]] = part
        return mask

    def __delitem__(self, frame: int) -> None:
        del self._parts[frame]

    def __contains__(self, frame: object) -> bool:
        return frame in self._parts

    def __iter__(self) -> Iterator[int]:
        return iter(self._parts)

    def __len__(self) -> int:
        return len(self._parts)


@dataclass
class ObjectTrack:
    id: int
    kind: str  # "appeared" | "disappeared"
    recording: str  # where the masks are: "query", "auxiliary" or "reference"
    masks: MutableMapping[int, np.ndarray] = field(default_factory=BoxedMasks)  # working frame -> (H, W) bool
    scores: dict[int, float] = field(default_factory=dict)  # working frame -> predicted IoU (1 = exact)
    source: str = ""  # "ground truth", "prompt", ...
    prompt_frames: list[int] = field(default_factory=list)  # working frames a person prompted
    stops: list[str] = field(default_factory=list)  # why propagation ended, each way
    label: str = ""
    unmarked: set[int] = field(default_factory=set)  # proposals: frames where VSCDNet does not mark the mask
    single_view: bool = False  # a proposal seen on one view only, where no other view shows its place
    carried: set[int] = field(default_factory=set)  # frames whose mask the features carried from a segmented one

    def __post_init__(self):
        if not isinstance(self.masks, BoxedMasks):
            self.masks = BoxedMasks(self.masks)

    def record(self) -> dict:
        """What labels.json says of the object."""
        record = {"kind": self.kind, "label": self.label or f"object {self.id}", "recording": self.recording,
                  "source": self.source, "frames_segmented": len(self.masks) - len(self.carried),
                  "prompt_frames": self.prompt_frames, "propagation_stopped": self.stops}
        if self.carried:
            record["frames_carried"] = len(self.carried)
        if self.unmarked:
            record["unmarked_frames"] = sorted(self.unmarked)
        if self.single_view:
            record["single_view"] = True
        return record

    def save(self, path: Path, key: str) -> None:
        frames = sorted(self.masks)
        shape = next(iter(self.masks.values())).shape if frames else (0, 0)
        save_npz(path, key, {"frames": np.array(frames, np.int64),
                             "scores": np.array([self.scores[f] for f in frames], np.float32),
                             "shape": np.array(shape, np.int64),
                             "bits": np.stack([np.packbits(self.masks[f]) for f in frames]) if frames
                             else np.zeros((0, 0), np.uint8),
                             "meta": np.array(json.dumps({"stops": self.stops, "prompt_frames": self.prompt_frames,
                                                          "carried": sorted(self.carried)}))})

    @classmethod
    def load(cls, path: Path, key: str, base: "ObjectTrack") -> "ObjectTrack | None":
        """The cached track at ``path`` when it was made from ``key`` (else None)."""
        def read(d) -> "ObjectTrack":
            shape = tuple(int(v) for v in d["shape"])
            n = shape[0] * shape[1]
            masks = BoxedMasks((int(f), np.unpackbits(b)[:n].reshape(shape).astype(bool))  # one whole at a time
                               for f, b in zip(d["frames"], d["bits"]))
            meta = json.loads(str(d["meta"]))
            scores = {int(f): float(s) for f, s in zip(d["frames"], d["scores"])}
            return cls(base.id, base.kind, base.recording, masks, scores, base.source, meta["prompt_frames"],
                       meta["stops"], base.label, carried=set(meta["carried"]))

        return load_npz(path, key, read)


class MaskSource(ABC):
    """Makes the tracks of the changed objects of one pair of recordings."""

    name: str

    @abstractmethod
    def tracks(self, frames: dict[str, FrameSet]) -> list[ObjectTrack]:
        """One track per object, masks at the working frames of ``frames[track.recording]``."""


class GroundTruthSource(MaskSource):
    """A generated pair's exact masks: appeared objects from the query's instance maps,
    disappeared ones from the auxiliary recording's."""

    name = "ground truth"

    def __init__(self, pair: Path, meta: dict, min_pixels: int = 1):
        self.pair, self.meta, self.min_pixels = Path(pair), meta, min_pixels

    def tracks(self, frames: dict[str, FrameSet]) -> list[ObjectTrack]:
        from annotator.synth.groundtruth import instance_map

        out = {}
        for o in self.meta["objects"]:
            if o["change"]:
                rec = "query" if o["change"] == "appeared" else "auxiliary"
                out[o["id"]] = ObjectTrack(o["id"], o["change"], rec, source=self.name)
        for rec in ("query", "auxiliary"):
            if rec not in frames:
                continue
            for i, src in enumerate(frames[rec].source_indices):
                ids = instance_map(self.pair, rec, src)
                if ids.shape[::-1] != frames[rec].size:
                    raise ValueError("ground-truth tracks need working frames at the generated resolution")
                for oid, track in out.items():
                    if track.recording == rec:
                        mask = ids == oid
                        if mask.sum() >= self.min_pixels:
                            track.masks[i], track.scores[i] = mask, 1.0
        return list(out.values())
