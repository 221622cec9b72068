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

from pathlib import Path

import cv2
from tqdm import tqdm

from annotator.io.atomic import atomic_dir, check_replaceable, write_image
from annotator.io.labels import LabelSet
from annotator.io.recording import open_recording
from annotator.io.pairs import find_pairs, read_meta


def main(data_dir: Path, out_root: Path, split: str = "test", progress: bool = True, force: bool = False) -> list[Path]:
    data_dir, out_root = Path(data_dir), Path(out_root)
    pairs = find_pairs(data_dir)
    for pair in pairs:  # every space is checked before any is written
        check_replaceable(out_root / split / pair.name, "export-paper", force)
    spaces = []
    for pair in tqdm(pairs, desc="export", disable=not progress):
        meta = read_meta(pair)
        labels = LabelSet.open(pair / "gt")
        space = out_root / split / f"{pair.name}"
        with atomic_dir(space, "export-paper", force) as tmp:
            for scene, rec in ((0, "reference"), (1, "query")):
                folder = tmp / f"scene{scene}_frames"
                folder.mkdir()
                for i, rgb in open_recording(pair / meta["recordings"][rec]["path"]).frames():
                    write_image(folder / f"scene{scene}_{i:04d}.jpg", rgb, [cv2.IMWRITE_JPEG_QUALITY, 95])
            masks = tmp / "change_mask_scene0_to_scene1_frames"
            masks.mkdir()
            for f in labels.frames:
                write_image(masks / f"change_mask_scene0_to_scene1_{f:04d}.png", labels.mask(f).astype("uint8") * 255)
        spaces.append(space)
    return spaces
