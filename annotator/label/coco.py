"""COCO-RLE labels (``labels/coco.json``): one image per query frame, one annotation per frame
and object, categories appeared / disappeared; encoded with pycocotools and checked by decoding
every mask back (RLE is column-major: a transposed mask would still "encode")."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from annotator.boxes import box_of
from annotator.io.atomic import write_json
from annotator.io.labels import frame_name

CATEGORIES = [{"id": 1, "name": "appeared", "supercategory": "change"},
              {"id": 2, "name": "disappeared", "supercategory": "change"}]
CATEGORY = {"appeared": 1, "disappeared": 2}


def encode(mask: np.ndarray) -> dict:
    from pycocotools import mask as rle

    code = rle.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": [int(v) for v in code["size"]], "counts": code["counts"].decode("ascii")}


def decode(code: dict) -> np.ndarray:
    from pycocotools import mask as rle

    return rle.decode({"size": code["size"], "counts": code["counts"].encode("ascii")}).astype(bool)


def instances(ids: np.ndarray) -> dict[int, dict]:
    """A label's objects (instance ids at the query's resolution): object id -> its COCO-RLE
    ``segmentation``, ``area`` and ``bbox``, each mask checked by decoding it back."""
    out = {}
    for oid in (int(v) for v in np.unique(ids) if v):
        mask = ids == oid
        code = encode(mask)
        if not np.array_equal(decode(code), mask):
            raise RuntimeError(f"COCO-RLE round trip failed for object {oid}")
        x0, y0, x1, y1 = box_of(mask)
        out[oid] = {"segmentation": code, "area": int(mask.sum()), "bbox": [int(x0), int(y0), int(x1 - x0),
                                                                             int(y1 - y0)]}
    return out


def ids_of(objects: dict[int, dict], size: tuple[int, int]) -> np.ndarray:
    """The instance ids (H, W) uint8 of a frame of ``size`` (w, h) back from its ``instances``."""
    ids = np.zeros(size[::-1], np.uint8)
    for oid, obj in objects.items():
        ids[decode(obj["segmentation"])] = oid
    return ids


def write(path: Path, frames: list[tuple[int, dict[int, dict]]], size: tuple[int, int],
          kinds: dict[int, str]) -> dict:
    """``frames``: (query frame number, its ``instances``) per labelled frame, each of ``size`` (w, h)."""
    images, annotations = [], []
    for frame, objects in frames:
        images.append({"id": int(frame), "file_name": f"{frame_name(frame)}.png", "width": int(size[0]),
                       "height": int(size[1])})
        for oid, obj in objects.items():
            annotations.append({"id": len(annotations) + 1, "image_id": int(frame), "object_id": oid,
                                "category_id": CATEGORY[kinds[oid]], **obj, "iscrowd": 0})
    coco = {"info": {"description": "VSCD change labels (annotate pair)"}, "images": images,
            "annotations": annotations, "categories": CATEGORIES}
    write_json(path, coco)
    return coco
