"""A classical prior for VSCDNet's patch correspondence (an extension; ``HeadConf.prior_flow``).

For a query frame and a candidate reference frame: ORB features matched by Hamming distance with
the ratio test, a whole-frame homography (MAGSAC++ with the annotator's degeneracy checks), then
DIS optical flow initialised with that homography, which follows the parallax a plane cannot.
The learned local correspondence then searches its k×k window around this flow instead of
around zero. Why: the frozen encoder's tokens align poorly on their own, and this prior is far
closer to the exact flow (the validation in ``train`` reports both errors; the figures are in the
model card). ORB, not SIFT: much faster at the model's input size and, matched this way, as
accurate. Frames are the model's square input frames (uint8 RGB); flows are
in pixels of them, the convention of ``correspondence.warp``: query pixel x corresponds to
reference pixel x + flow.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from annotator.threads import thread_map
from annotator.warps.homography import estimate, warp_points

confs = {
    "default": {"orb_features": 2000, "fast_threshold": 10, "ratio": 0.85, "flow_size": 128, "dis_preset": "medium",
                "homography": {"ransac_px": 7.5, "min_inliers": 15, "min_spread": 0.04, "margin": None},
                "workers": 2},  # threads: OpenCV releases the GIL, and its own parallelism leaves cores idle here
}
DIS_PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
               "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}


@dataclass
class PreparedFrame:
    keypoints: np.ndarray          # (N, 2) float32 pixels
    descriptors: np.ndarray | None  # (N, 32) uint8 ORB, None without keypoints
    grey: np.ndarray               # (flow_size, flow_size) uint8, DIS's input


class FlowPrior:
    """Prior flows from the frames of a query keyframe set to those of a reference set: the
    reference frames are prepared once (``set_query`` then swaps the query frames). Frames and
    pairs are worked on by ``workers`` threads, each with its own OpenCV objects; every result
    depends on its own inputs only, so it is the same with any number of workers."""

    def __init__(self, ref_frames: np.ndarray, conf: dict | None = None, out_size: int | None = None):
        self.conf = dict(confs["default"], **(conf or {}))
        if ref_frames.ndim != 4 or ref_frames.shape[1] != ref_frames.shape[2]:
            raise ValueError(f"FlowPrior expects the model's square frames (T, S, S, 3), got {ref_frames.shape}")
        self.size = int(ref_frames.shape[1])
        self.out_size = out_size or self.size  # flows are returned on this grid, in its pixels
        self._local = threading.local()
        self.ref = self._map(self._prepare, list(ref_frames))
        self.query: list[PreparedFrame] = []
        self.reliable: dict[tuple[int, int], bool] = {}  # (query, reference) → a homography was found for its flow

    def set_query(self, query_frames: np.ndarray) -> "FlowPrior":
        if query_frames.shape[1:3] != (self.size, self.size):
            raise ValueError(f"query frames {query_frames.shape[1:3]} differ from the reference frames' {self.size}²")
        self.query, self.reliable = self._map(self._prepare, list(query_frames)), {}
        return self

    def _map(self, fn, items: list) -> list:
        return list(thread_map(fn, items, self.conf["workers"] if len(items) > 1 else 1))

    def _tools(self) -> threading.local:
        """This thread's ORB detector, matcher and DIS (OpenCV objects are not shared across threads)."""
        t = self._local
        if not hasattr(t, "dis"):
            t.orb = cv2.ORB_create(nfeatures=self.conf["orb_features"], fastThreshold=self.conf["fast_threshold"])
            t.matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
            t.dis = cv2.DISOpticalFlow_create(DIS_PRESETS[self.conf["dis_preset"]])
        return t

    def _prepare(self, frame: np.ndarray) -> PreparedFrame:
        grey = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY)
        kps, desc = self._tools().orb.detectAndCompute(grey, None)
        small = cv2.resize(grey, (self.conf["flow_size"],) * 2, interpolation=cv2.INTER_AREA)
        return PreparedFrame(np.array([k.pt for k in kps], np.float32).reshape(-1, 2), desc, small)

    def homography(self, q: int, r: int) -> np.ndarray | None:
        """Query pixels → reference pixels, or None where no reliable homography exists."""
        a, b = self.query[q], self.ref[r]
        if a.descriptors is None or b.descriptors is None or len(a.keypoints) < 2 or len(b.keypoints) < 2:
            return None
        pairs = self._tools().matcher.knnMatch(a.descriptors, b.descriptors, k=2)
        good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < self.conf["ratio"] * m[1].distance]
        src = a.keypoints[[m.queryIdx for m in good]].reshape(-1, 2)
        dst = b.keypoints[[m.trainIdx for m in good]].reshape(-1, 2)
        warp = estimate(src, dst, self.conf["homography"], (self.size, self.size))
        return warp.H if warp.reliable else None

    def flow(self, q: int, r: int) -> np.ndarray:
        """(out_size, out_size, 2) pixel flow from query frame q to reference frame r."""
        n = self.conf["flow_size"]
        H = self.homography(q, r)
        self.reliable[(q, r)] = H is not None
        init = np.zeros((n, n, 2), np.float32)
        if H is not None:
            s = np.diag([n / self.size, n / self.size, 1.0])
            Hs = s @ H @ np.linalg.inv(s)
            ys, xs = np.mgrid[0:n, 0:n]
            grid = np.stack([xs, ys], -1).reshape(-1, 2)
            init = (warp_points(Hs, grid) - grid).reshape(n, n, 2).astype(np.float32)
        flow = self._tools().dis.calc(self.query[q].grey, self.ref[r].grey, init)
        if self.out_size == n:
            return flow
        return cv2.resize(flow, (self.out_size,) * 2, interpolation=cv2.INTER_LINEAR) * (self.out_size / n)

    def __call__(self, query_index, ref_index) -> torch.Tensor:
        """(N, 2, out_size, out_size) pixel flows for the pairs (query_index[i], ref_index[i])."""
        flows = self._map(lambda qr: self.flow(*qr), [(int(q), int(r)) for q, r in zip(query_index, ref_index)])
        return torch.from_numpy(np.stack(flows).transpose(0, 3, 1, 2).copy())
