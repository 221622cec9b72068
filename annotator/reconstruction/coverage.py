"""View coverage: which places another recording's cameras see, in the reconstruction's frame.

Automatic discovery asks VSCDNet what a query frame shows that the reference does not; where the
reference never looked, *everything* there is "not in the reference", and an unchanged object gets
proposed as appeared (on the validation pairs 6 of 10 invented objects; a person could not call them
changed either). This stage places the reference's keyframes in the query + auxiliary reconstruction,
so that an object's 3-D points can be tested against the reference's views.

Each reference keyframe is registered by absolute pose (RANSAC PnP, then refinement) against the 3-D
points its most similar reconstructed keyframes observe (retrieval by the job's own vocabulary; the
descriptors of those observations matched with the chain's matcher). The reconstruction itself is not
changed: putting the reference into the joint bundle adjustment can fold a good query + auxiliary model
into a wrong one (one of three test pairs), while an absolute pose fails alone.

Occlusion is not modelled: a point counts as seen by a frame when it projects inside the image in
front of the camera, so the test errs towards "seen" (it can only keep a proposal that should go).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from annotator.geometry import project
from annotator.ingest import FrameSet, keyframes_within
from annotator.io.cache import cached_npz
from annotator.matching import match
from annotator.matching.features import FeatureSet
from annotator.matching.retrieval import RetrievalIndex
from annotator.reconstruction.model import Model3D
from annotator.reconstruction.poses import absolute_pose, correspondences, pinhole_camera
from annotator.signals import import_pycolmap

confs = {"default": {"keyframes": 40, "top_k": 5, "min_inliers": 30, "min_registered": 0.75, "min_share": 0.5,
                     "min_depth": 0.05, "match": match.confs["mnn-ratio"]}}
# min_inliers 30 (twice the reconstruction's own 15): cross-recording poses rest on fewer, wider-baseline
# matches; min_registered 0.75: with a quarter of the reference's views unknown, "no registered view sees it"
# no longer means "the reference never shows it"; min_share 0.5: a majority of the object's points in one
# view; min_depth: how far in front of a camera a point must lie to count as seen (the reconstruction's units).
# All set before measuring, not tuned.


@dataclass
class ViewCoverage:
    """The registered keyframes of one recording (``poses``: working frame -> cam_from_world) among its
    ``keyframes`` tried, in the coordinates of ``model``; ``conf`` the stage's (its bars)."""

    conf: dict
    recording: str
    model: Model3D
    keyframes: list[int]
    poses: dict[int, np.ndarray] = field(default_factory=dict)

    @property
    def registered_share(self) -> float:
        return len(self.poses) / len(self.keyframes) if self.keyframes else 0.0

    @property
    def usable(self) -> bool:
        """Enough of the recording's views are known for "none of them sees it" to mean something."""
        return self.model.ok and self.registered_share >= self.conf["min_registered"]

    def shares(self, points: np.ndarray) -> np.ndarray:
        """Per registered keyframe (in frame order): the share of ``points`` (N, 3) in its view."""
        camera = self.model.camera
        out = []
        for f in sorted(self.poses):
            uv, z = project(camera, self.poses[f], points)
            inside = (z > self.conf["min_depth"]) & (uv[:, 0] >= -0.5) & (uv[:, 0] < camera.width - 0.5) & \
                (uv[:, 1] >= -0.5) & (uv[:, 1] < camera.height - 0.5)
            out.append(float(inside.mean()) if len(points) else 0.0)
        return np.array(out)

    def sees(self, points: np.ndarray) -> bool | None:
        """Whether some registered view holds at least ``min_share`` of ``points``; None where it cannot be
        told (too few views registered, or no points)."""
        if not self.usable or len(points) == 0:
            return None
        return bool((self.shares(points) >= self.conf["min_share"]).any())

    def summary(self) -> dict:
        return {"recording": self.recording, "registered": len(self.poses), "keyframes": len(self.keyframes),
                "usable": self.usable}


def summary_line(s: dict) -> str:
    head = f"{s['recording']} views: {s['registered']}/{s['keyframes']} keyframes placed in the reconstruction"
    return head + ("; appeared proposals no reference view shows are rejected" if s["usable"] else
                   "; too few to tell which places the reference never shows (no proposal rejected for it)")


def main(conf: dict, model: Model3D, matched, recording: str,
         describe: Callable[[], tuple[FrameSet, FeatureSet]], out: Path) -> ViewCoverage:
    """Register the keyframes of ``recording`` into ``model``, built from ``matched`` (the matching chain's
    result); ``describe`` gives the recording's frames and features (called only where the model is usable: the
    chain's where the job matched it, else its keyframes described). The poses are cached under ``out/coverage``
    on the conf, the reconstruction and the features."""
    if not model.ok:
        return ViewCoverage(conf, recording, model, [])
    frames, features = describe()
    if tuple(frames.size) != (model.camera.width, model.camera.height):  # another camera: the intrinsics differ
        return ViewCoverage(conf, recording, model, [])
    keyframes = keyframes_within(len(frames), conf["keyframes"])
    coverage = ViewCoverage(conf, recording, model, keyframes)
    known = {r: f for r, f in matched.features.items() if r != recording}
    key = [conf, features.key, {r: f.key for r, f in sorted(known.items())}, matched.retrieval.key,
           model.camera.to_dict(), hashlib.sha1(np.ascontiguousarray(model.points).tobytes()).hexdigest()]

    def build() -> tuple[dict[int, np.ndarray], dict[str, np.ndarray]]:
        described = matched.retrieval.descriptors.get(recording)  # the chain's, where it matched the recording
        descriptors = {i: described[i] if described is not None else matched.retrieval.vocabulary.vlad(
            features.descriptors(i)) for i in keyframes}
        poses = _register(conf, model, keyframes, features, known, descriptors, matched.retrieval)
        done = sorted(poses)
        return poses, {"frames": np.array(done, int), "poses": np.array([poses[f] for f in done]).reshape(-1, 4, 4)}

    coverage.poses = cached_npz(Path(out) / "coverage" / f"{recording}.npz", key,
                                lambda saved: {int(f): T for f, T in zip(saved["frames"], saved["poses"])}, build)
    return coverage


def _register(conf: dict, model: Model3D, keyframes: list[int], features: FeatureSet,
              model_features: dict[str, FeatureSet], descriptors: dict[int, np.ndarray],
              retrieval: RetrievalIndex) -> dict[int, np.ndarray]:
    """Each keyframe's pose against the points its ``top_k`` most similar reconstructed keyframes observe."""
    pycolmap = import_pycolmap()

    pycolmap.set_random_seed(0)  # RANSAC: the same poses for the same inputs
    known = [(rec, f) for rec in sorted(model.poses) if rec in model_features for f in sorted(model.poses[rec])
             if len(model.observations.get((rec, f), ((), ()))[0])]
    if not known:
        return {}
    database = np.stack([retrieval.descriptors[rec][f] for rec, f in known])
    cam = pinhole_camera(model.camera)
    poses = {}
    for i in keyframes:
        nearest = [known[k] for k in np.argsort(-(database @ descriptors[i]))[:conf["top_k"]]]
        kp_ids, pt_ids = correspondences(conf["match"], model, features.descriptors(i),
                                          [(rec, f, model_features[rec]) for rec, f in nearest])
        found = absolute_pose(cam, features.keypoints(i)[kp_ids], model.points[pt_ids], conf["min_inliers"])
        if found is not None:
            poses[i] = found[0]
    return poses
