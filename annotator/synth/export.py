"""Export generated pairs to the paper's public code layout (``annotate export-paper``).

    <root>/<split>/<space>/scene0_frames/scene0_0000.jpg          reference frames
    <root>/<split>/<space>/scene1_frames/scene1_0000.jpg          query frames
    <root>/<split>/<space>/change_mask_scene0_to_scene1_frames/change_mask_scene0_to_scene1_0000.png

One pair is one space with the directed pair 0 → 1 (reference = scene0, query = scene1, masks
aligned to the query). Masks are written as lossless PNG, not JPEG as in the public data: JPEG
ringing around a binary mask turns into false positives under that code's ``mask > 0`` rule, so
its mask file pattern must read ``.png``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
from tqdm import tqdm

from annotator.errors import InputError
from annotator.io.atomic import atomic_dir, check_replaceable, write_image
from annotator.io.labels import LabelSet
from annotator.io.recording import open_recording
from annotator.io.pairs import find_pairs, read_meta


@dataclass
class Space:
    """One directed pair to export: the recordings and the labels of the query."""

    name: str
    reference: Path
    query: Path
    labels: LabelSet


def generated_spaces(data_dir: Path) -> list[Space]:
    spaces = []
    for pair in find_pairs(data_dir):
        meta = read_meta(pair)
        spaces.append(Space(pair.name, pair / meta["recordings"]["reference"]["path"],
                            pair / meta["recordings"]["query"]["path"], LabelSet.open(pair / "gt")))
    return spaces


def labelled_space(labels_dir: Path, reference: Path | None = None, query: Path | None = None,
                   roots: list[Path] = ()) -> Space:
    """The labels ``annotate pair`` wrote, with the recordings they were made from (``LabelSet.recording``: given,
    or named by labels.json where that is trusted; checked by fingerprint)."""
    labels = LabelSet.open(labels_dir)
    if reference is None and not labels.index.get("reference"):
        raise InputError(f"{labels_dir}: these labels name no reference recording; the paper's layout needs one "
                         "(run annotate pair with --ref, or pass --ref)")
    return Space(Path(labels_dir).resolve().parent.name, labels.recording("reference", reference, roots),
                 labels.recording("query", query, roots), labels)


def main(spaces: list[Space], out_root: Path, split: str = "test", progress: bool = True,
         force: bool = False) -> list[Path]:
    out_root = Path(out_root)
    for space in spaces:  # every space is checked before any is written
        check_replaceable(out_root / split / space.name, "export-paper", force)
    written = []
    for space in tqdm(spaces, desc="export", disable=not progress):
        final = out_root / split / space.name
        with atomic_dir(final, "export-paper", force) as tmp:
            for scene, recording in ((0, space.reference), (1, space.query)):
                folder = tmp / f"scene{scene}_frames"
                folder.mkdir()
                for i, rgb in open_recording(recording).frames():
                    write_image(folder / f"scene{scene}_{i:04d}.jpg", rgb, [cv2.IMWRITE_JPEG_QUALITY, 95])
            masks = tmp / "change_mask_scene0_to_scene1_frames"
            masks.mkdir()
            for f in space.labels.frames:
                write_image(masks / f"change_mask_scene0_to_scene1_{f:04d}.png",
                            space.labels.mask(f).astype("uint8") * 255)
        written.append(final)
    return written
