"""The records of discovery: a candidate (one region of one keyframe), a proposal (a group of them) and what
became of it (:class:`Status`, the decision the code branches on; ``Proposal.note`` says it to a person, with the
figures behind it)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from annotator.label.prompts import FramePrompt, ObjectPrompt


class Status(str, Enum):
    """What became of a candidate group (the summary counts by it)."""

    CONFIRMED = "confirmed"
    CORRECTED = "confirmed, corrected by the prompts file"
    KEPT = "confirmed, kept by the prompts file"
    SINGLE_VIEW = "confirmed, single view"
    REMOVED = "removed by the prompts file"
    PERSONS_OBJECT = "dropped: a person's object is there"
    MERGED = "merged into another proposal"
    SIGHTING = "a sighting of a proposed object"
    DISAPPEARED_PLACE = "rejected: the place of a disappeared object"
    UNCONFIRMED = "rejected: too few sightings, none confident"
    TOO_MANY = "rejected: too many proposals"
    FEW_KEYFRAMES = "rejected: seen on too few keyframes"
    UNCHANGED = "rejected: mostly unchanged"
    NOT_IN_REFERENCE = "rejected: not seen in the reference"


CONFIRMED = (Status.CONFIRMED, Status.CORRECTED, Status.KEPT, Status.SINGLE_VIEW)
UNTRACKED = (Status.DISAPPEARED_PLACE, Status.UNCONFIRMED, Status.TOO_MANY)  # rejected as a group, before tracking


@dataclass
class Candidate:
    """One region of one keyframe's change mask."""

    kind: str
    recording: str  # where it was seen (the role "query" of its VSCDNet run)
    frame: int  # source frame number
    box: tuple[float, float, float, float]  # source pixels
    area: float  # share of the frame
    score: float  # mean change probability inside the region
    veto: float | None = None  # appeared: mean probability of the auxiliary → query run there (a disappeared place)
    pixels: np.ndarray | None = field(default=None, repr=False, compare=False)  # the region, at the map's size
    point: tuple[float, float] | None = None  # source pixels: the click that prompts it (None: its box)


@dataclass
class Proposal:
    """A group of candidates: one object when confirmed (``id`` set), else a rejected candidate."""

    kind: str
    recording: str
    frames: list[int]
    best: Candidate  # the largest sighting: where the object is shown to the reviewer
    score: float  # the best sighting's mean probability
    id: int | None = None
    status: Status = Status.CONFIRMED
    note: str = ""  # the status said to a person, with its figures (labels.json, the review)
    sightings: list[Candidate] = field(default_factory=list)  # the largest one per keyframe: the object's prompts
    evidence: float | None = None  # the share of its track's keyframes where VSCDNet marks its mask (tracked ones)
    in_reference: bool | None = None  # appeared: whether a reference view shows its 3-D points (None: not known)
    single_view: bool = False  # seen on fewer keyframes than needed, and no other view of the place was found

    def prompt(self) -> ObjectPrompt:
        """A box (or a click) on every keyframe it was seen on: propagation restarts from each, so the track
        covers the frames between sightings even where it would lose the object on the way."""
        return ObjectPrompt(self.id, self.kind, self.recording,
                            tuple(FramePrompt(c.frame, points=(c.point,), labels=(1,)) if c.point
                                  else FramePrompt(c.frame, c.box) for c in self.sightings or [self.best]),
                            label=f"proposed {self.kind}")

    def record(self) -> dict:
        return {"id": self.id, "kind": self.kind, "recording": self.recording, "frames": self.frames,
                "frame": self.best.frame, "box": [round(v, 1) for v in self.best.box],
                "click": [round(v, 1) for v in self.best.point] if self.best.point else None,
                "score": round(self.score, 3),
                "evidence": None if self.evidence is None else round(self.evidence, 3),
                "in_reference": self.in_reference, "single_view": self.single_view,
                "status": self.note or self.status.value}

    @property
    def confirmed(self) -> bool:
        return self.status in CONFIRMED

    def decide(self, status: Status, note: str = "") -> None:
        """Set what became of the proposal (``note``: its wording for a person, with the figures)."""
        self.status, self.note = status, note
