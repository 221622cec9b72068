"""Regions of a change map and the candidates they give (pure: numpy and OpenCV on the maps)."""

from __future__ import annotations

import cv2
import numpy as np

from annotator.label.proposals.change_maps import ROLES, ChangeMaps
from annotator.label.proposals.records import Candidate


def deepest(pixels: np.ndarray) -> tuple[float, float]:
    """(x, y) of a region's pixel farthest from its boundary; of several (a ridge), the one nearest the
    region's centroid."""
    depth = cv2.distanceTransform(np.pad(pixels.astype(np.uint8), 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
    ys, xs = np.nonzero(depth >= depth.max() * 0.999)
    cy, cx = (v.mean() for v in np.nonzero(pixels))
    k = int(np.argmin((xs - cx) ** 2 + (ys - cy) ** 2))
    return float(xs[k]), float(ys[k])


def regions(prob: np.ndarray, threshold: float, min_area: float,
            close: int = 0) -> list[tuple[tuple, float, float, np.ndarray]]:
    """(box, area share, mean probability, pixels) of every region of ``prob >= threshold`` of at least
    ``min_area``; marked pixels less than ``close`` px apart belong to one region."""
    marked = (prob >= threshold).astype(np.uint8)
    joined = marked
    if close > 1:  # an odd side: an even kernel's closing shifts the mask by a pixel
        joined = cv2.morphologyEx(marked, cv2.MORPH_CLOSE, np.ones((close | 1, close | 1), np.uint8)) | marked
    n, labels = cv2.connectedComponents(joined, connectivity=8)
    out = []
    for i in range(1, n):
        pixels = (labels == i) & marked.astype(bool)
        area = int(pixels.sum())
        if area >= min_area * prob.size:
            ys, xs = np.nonzero(pixels)
            out.append(((float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)),
                        float(area / prob.size), float(prob[pixels].mean()), pixels))
    return out


def candidates(conf: dict, maps: ChangeMaps) -> list[Candidate]:
    """Every keyframe region of the appeared and disappeared runs. VSCDNet marks on a query frame both what
    appeared and where something disappeared; an appeared candidate gets the mean probability of the veto run
    over its region (high: the place of a disappeared object, which the auxiliary recording still shows). A
    region the veto run marks only in part (an appeared object touching a disappeared one's place) is cut to
    its unmarked pixels, so that its box holds the appeared object alone."""
    found = []
    for kind, (_, query) in ROLES.items():
        for frame in maps.frames.get(kind, []):
            prob = maps.on(kind, frame)
            against = maps.on("veto", frame) if kind == "appeared" else None
            close = round(conf["close_gap"] * min(prob.shape))
            for box, area, score, pixels in regions(prob, maps.threshold, conf["min_area"], close):
                if against is None:
                    found.append(Candidate(kind, query, frame, box, area, score, pixels=pixels))
                    continue
                veto = float(against[pixels].mean())
                parts = [] if veto >= conf["veto"] else \
                    regions(np.where(pixels & (against < maps.threshold), prob, 0), maps.threshold, conf["min_area"],
                            close)
                for box, area, score, part in parts or [(box, area, score, pixels)]:
                    found.append(Candidate(kind, query, frame, box, area, score, float(against[part].mean()), part))
    return found
