"""Stage: the joint reconstruction of all recordings (pycolmap), read by the 3-D warps and the reference-view check.

Keyframes of every recording go into one model, built from the project's own feature cache (keypoints written
to a COLMAP database, matches from our matcher) on an explicit pair list — a temporal window within each
recording plus retrieval top-k across recordings, never exhaustive. The other frames are registered by absolute
pose against the keyframes' 3-D points. Intrinsics come from the user when given (fixed in bundle adjustment),
else COLMAP estimates them.
"""

from __future__ import annotations

import errno
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from annotator.geometry import PinholeCamera, opencv_to_colmap_pixels
from annotator.io.atomic import mount_point
from annotator.ingest import FrameSet, keyframes_within
from annotator.io.cache import cached_dir
from annotator.matching import match
from annotator.matching.features import FeatureSet
from annotator.matching.retrieval import RetrievalIndex
from annotator.reconstruction.model import Model3D, from_pycolmap, load, save
from annotator.reconstruction.poses import absolute_pose, correspondences
from annotator.signals import COLMAP_QUIET_LOG_LEVEL, import_pycolmap

confs = {"default": {"match": match.confs["mnn-ratio"], "keyframes": 40, "temporal_window": 3, "cross_top_k": 5,
                     "min_pose_inliers": 15, "min_registered": 0.3}}


@dataclass
class Inputs:
    """What the reconstruction reads: the earlier stages' artefacts for every recording."""

    frames: dict[str, FrameSet]
    features: dict[str, FeatureSet]
    retrieval: RetrievalIndex


def main(conf: dict, m: Inputs, out: Path, intrinsics: PinholeCamera | None = None,
         verbose: bool = False) -> Model3D:
    """Build (or load from ``out/colmap``) the joint model of all recordings in ``m`` (any object
    with the fields of :class:`Inputs`, e.g. the matching chain's result); when too
    few keyframes register, retry once with 1.5x the keyframes and a wider temporal window.
    Deterministic for the same inputs (seeded RANSAC and mapper, one mapper thread); the cache is
    keyed on the settings, the intrinsics and every recording's feature cache. COLMAP's own log
    lines are shown only when ``verbose``."""
    pycolmap = import_pycolmap()

    work = Path(out) / "colmap"
    key = {"conf": conf, "intrinsics": intrinsics.to_dict() if intrinsics else None,
           "features": {rec: f.key for rec, f in sorted(m.features.items())}, "retrieval": m.retrieval.key}

    def build(tmp: Path) -> None:
        pycolmap.logging.minloglevel = 0 if verbose else COLMAP_QUIET_LOG_LEVEL
        _check_space(m, work)
        model = _reconstruct(conf, m, tmp / "run", intrinsics)
        if not model.ok:
            denser = dict(conf, keyframes=int(1.5 * conf["keyframes"]), temporal_window=conf["temporal_window"] + 2)
            retry = _reconstruct(denser, m, tmp / "run", intrinsics)
            model = retry if retry.ok else Model3D(False, f"{model.reason}; retry with denser keyframes: "
                                                          f"{retry.reason}")
        save(tmp, model, key)

    return cached_dir(work, key, load, build, "colmap", "reconstruction", "reconstructing again",
                      index="model.json")


def _check_space(m: Inputs, work: Path) -> None:
    """COLMAP aborts the whole process (a native stack dump) where its database or model cannot be written, so a
    full disk is told before it starts: it needs less than half the features' size (the example: 2.2 MB of model
    and database beside 10 MB of features), plus 4 MiB."""
    need = sum(f.keypoints_all.nbytes + f.descriptors_all.nbytes for f in m.features.values()) // 2 + (4 << 20)
    disk = mount_point(work)
    if shutil.disk_usage(disk).free < need:
        raise OSError(errno.ENOSPC, f"the reconstruction needs about {need >> 20} MiB", str(work))


def _reconstruct(conf: dict, m: Inputs, work: Path, intrinsics: PinholeCamera | None) -> Model3D:
    pycolmap = import_pycolmap()

    shutil.rmtree(work, ignore_errors=True)  # a folder of this run's own temporary output
    (work / "images").mkdir(parents=True)
    names: dict[str, tuple[str, int]] = {}
    for rec, frame_set in m.frames.items():
        (work / "images" / rec).mkdir()
        for i in keyframes_within(len(frame_set), conf["keyframes"]):
            name = f"{rec}/{i:06d}.png"
            os.symlink(frame_set.path(i).resolve(), work / "images" / name)
            names[name] = (rec, i)
    db_path = work / "database.db"
    pycolmap.Database.open(db_path).close()
    reader = pycolmap.ImageReaderOptions()
    if intrinsics is not None:
        reader.camera_model = "PINHOLE"
        cx, cy = opencv_to_colmap_pixels([intrinsics.cx, intrinsics.cy])
        reader.camera_params = f"{intrinsics.fx},{intrinsics.fy},{cx},{cy}"
    else:
        reader.camera_model = "SIMPLE_RADIAL"
    pycolmap.import_images(db_path, work / "images", pycolmap.CameraMode.SINGLE, list(names), reader)
    db = pycolmap.Database.open(db_path)
    ids = {im.name: im.image_id for im in db.read_all_images()}
    for name, iid in ids.items():
        rec, i = names[name]
        db.write_keypoints(iid, opencv_to_colmap_pixels(m.features[rec].keypoints(i)).astype(np.float32))
    pairs = _pair_list(conf, m, names)
    for a, b in pairs:
        (ra, ia), (rb, ib) = names[a], names[b]
        mm = match.match_descriptors(conf["match"], m.features[ra].descriptors(ia),
                                     m.features[rb].descriptors(ib))
        db.write_matches(ids[a], ids[b], mm.astype(np.uint32))
    db.close()
    (work / "pairs.txt").write_text("\n".join(f"{a} {b}" for a, b in pairs))
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = 0
    pycolmap.set_random_seed(0)
    pycolmap.verify_matches(db_path, work / "pairs.txt", verification)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = 1  # more threads make the registered set depend on timing
    opts.random_seed = 0
    opts.mapper.abs_pose_min_num_inliers = conf["min_pose_inliers"]
    opts.min_num_matches = conf["min_pose_inliers"]
    if intrinsics is not None:
        opts.ba_refine_focal_length = opts.ba_refine_principal_point = opts.ba_refine_extra_params = False
    models = pycolmap.incremental_mapping(db_path, work / "images", work / "sparse", options=opts)
    if not models:
        return Model3D(False, "COLMAP found no initial pair (too few verified matches)")
    rec_model = max(models.values(), key=lambda r: r.num_reg_images())
    share = rec_model.num_reg_images() / len(names)
    if share < conf["min_registered"]:
        return Model3D(False, f"only {share:.0%} of the keyframes registered")
    registered = {rec for name, (rec, _) in names.items()
                  if name in {im.name for im in rec_model.images.values() if im.has_pose}}
    unregistered = sorted(set(m.frames) - registered)
    if unregistered:
        return Model3D(False, f"no keyframe of {', '.join(unregistered)} registered")
    model = from_pycolmap(rec_model, names, m.frames["query"].size)
    _register_remaining(conf, rec_model, model, m)
    return model


def _pair_list(conf: dict, m: Inputs, names: dict[str, tuple[str, int]]) -> list[tuple[str, str]]:
    by_rec: dict[str, list[str]] = {}
    for name, (rec, _) in sorted(names.items()):
        by_rec.setdefault(rec, []).append(name)
    pairs = set()
    for seq in by_rec.values():
        for a in range(len(seq)):
            for b in range(a + 1, min(a + 1 + conf["temporal_window"], len(seq))):
                pairs.add((seq[a], seq[b]))
    order = sorted(names)
    g = np.stack([m.retrieval.descriptors[names[n][0]][names[n][1]] for n in order])
    rec_of = np.array([names[n][0] for n in order])
    sim = g @ g.T
    for a in range(len(order)):
        other = np.flatnonzero(rec_of != rec_of[a])
        for b in other[np.argsort(-sim[a, other])[:conf["cross_top_k"]]]:
            pairs.add(tuple(sorted((order[a], order[b]))))
    return sorted(pairs)



def _register_remaining(conf: dict, rec_model, model: Model3D, m: Inputs) -> None:
    """Absolute pose of every non-keyframe against the 3-D points of its nearest keyframes."""
    cam = next(iter(rec_model.cameras.values()))
    for rec, frame_set in m.frames.items():
        keys = sorted(model.poses.get(rec, {}))
        if not keys:
            continue
        feats = m.features[rec]
        for i in range(len(frame_set)):
            if i in model.poses[rec]:
                continue
            near = sorted(keys, key=lambda k: abs(k - i))[:2]
            kp_ids, pt_ids = correspondences(conf["match"], model, feats.descriptors(i),
                                             [(rec, k, feats) for k in near])
            found = absolute_pose(cam, feats.keypoints(i)[kp_ids], model.points[pt_ids], conf["min_pose_inliers"])
            if found is None:
                continue
            model.poses[rec][i], inliers = found
            model.observations[(rec, i)] = (kp_ids[inliers], pt_ids[inliers])



def summary(model: Model3D, frames: dict) -> dict:
    """What a person needs of a reconstruction: ok, why not, frames registered per recording."""
    return {"ok": model.ok, "reason": model.reason,
            "registered": {r: len(model.poses.get(r, {})) for r in frames},
            "frames": {r: len(f) for r, f in frames.items()},
            "camera": model.camera.to_dict() if model.camera else None}


def summary_line(s: dict) -> str:
    registered = ", ".join(f"{r} {s['registered'][r]}/{s['frames'][r]}" for r in s["frames"])
    return f"reconstruction: registered {registered}" if s["ok"] else f"reconstruction failed: {s['reason']}"
