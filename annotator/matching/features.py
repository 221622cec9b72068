"""Stage: local features (SIFT / RootSIFT, OpenCV) for every working frame of a recording.

Cached under ``<out>/features/<name>/`` as memory-mapped arrays (keypoints, descriptors,
per-frame offsets); every warp mode (homography, COLMAP) reads this one cache."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from annotator.ingest import FrameSet
from annotator.io.cache import cached_dir
from annotator.threads import thread_map

confs = {
    "rootsift": {"max_keypoints": 2048, "contrast_threshold": 0.02, "root": True},
    "sift": {"max_keypoints": 2048, "contrast_threshold": 0.04, "root": False},
}


def extract(conf: dict, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(keypoints (N, 2) float32 in OpenCV pixels, descriptors (N, 128) float32)."""
    sift = cv2.SIFT_create(nfeatures=conf["max_keypoints"], contrastThreshold=conf["contrast_threshold"])
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    kps, desc = sift.detectAndCompute(gray, None)
    if desc is None:
        return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32)
    if conf["root"]:  # RootSIFT: L1-normalise, square root (Hellinger kernel)
        desc = np.sqrt(desc / np.maximum(desc.sum(1, keepdims=True), 1e-7))
    else:
        desc = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-7)
    return np.array([k.pt for k in kps], np.float32).reshape(-1, 2), desc.astype(np.float32)


@dataclass
class FeatureSet:
    """The features of one recording's working frames."""

    root: Path
    key: dict  # what the features were computed from: the next stages key their caches on it
    keypoints_all: np.ndarray
    descriptors_all: np.ndarray
    offsets: np.ndarray

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def keypoints(self, i: int) -> np.ndarray:
        return np.asarray(self.keypoints_all[self.offsets[i]:self.offsets[i + 1]])

    def descriptors(self, i: int) -> np.ndarray:
        return np.asarray(self.descriptors_all[self.offsets[i]:self.offsets[i + 1]], np.float32)

    @classmethod
    def load(cls, root: Path) -> "FeatureSet":
        return cls(root, json.loads((root / "index.json").read_text())["key"],
                   np.load(root / "keypoints.npy", mmap_mode="r"),
                   np.load(root / "descriptors.npy", mmap_mode="r"), np.load(root / "offsets.npy"))


def main(conf: dict, frames: FrameSet, out_dir: Path, progress: bool = True) -> FeatureSet:
    root = Path(out_dir) / "features" / frames.name
    key = {"conf": conf, "frames": json.loads((frames.root / "index.json").read_text())["key"]}

    def build(tmp: Path) -> None:
        kps, descs, offsets = [], [], [0]
        extracted = thread_map(lambda i: extract(conf, frames.image(i)), range(len(frames)))
        for k, d in tqdm(extracted, total=len(frames), desc=f"features {frames.name}", disable=not progress,
                         leave=False):
            kps.append(k)
            descs.append(d.astype(np.float16))
            offsets.append(offsets[-1] + len(k))
        np.save(tmp / "keypoints.npy", np.concatenate(kps) if kps else np.zeros((0, 2), np.float32))
        np.save(tmp / "descriptors.npy", np.concatenate(descs) if descs else np.zeros((0, 128), np.float16))
        np.save(tmp / "offsets.npy", np.array(offsets, np.int64))

    return cached_dir(root, key, FeatureSet.load, build, "features", "feature", "extracting again")
