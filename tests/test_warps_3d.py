"""3-D warps: the visual hull and the plane-induced homography on exact geometry, the fallback
to homography, and the COLMAP reconstruction against ground-truth poses."""

import json

import numpy as np
import pytest

from annotator.geometry import PinholeCamera, look_at, project
from annotator.matching import chain
from annotator.metrics import iou
from annotator.reconstruction import reconstruct
from annotator.reconstruction.model import Model3D
from annotator.warps import auto, colmap
from annotator.warps.homography import warp_mask

CAM = PinholeCamera.from_fov(320, 240, 60)
CUBE_LO, CUBE_HI = np.array([-0.1, -0.1, 0.0]), np.array([0.1, 0.1, 0.2])


def _cube_mask(pose: np.ndarray) -> np.ndarray:
    """Exact silhouette of the cube (ray casting against the box, slab method)."""
    rays_cam = CAM.pixel_rays().reshape(-1, 3)
    R, t = pose[:3, :3], pose[:3, 3]
    origin = -R.T @ t
    d = rays_cam @ R  # world directions
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (CUBE_LO - origin) / d, (CUBE_HI - origin) / d
    near = np.minimum(t0, t1).max(1)
    far = np.maximum(t0, t1).min(1)
    return ((near <= far) & (far > 0)).reshape(CAM.height, CAM.width)


def _cube_model(poses: dict[str, dict[int, np.ndarray]]) -> tuple[Model3D, np.ndarray]:
    g = np.linspace(0, 1, 5)
    surf = np.array([[x, y, z] for x in g for y in g for z in g if min(x, y, z) == 0 or max(x, y, z) == 1])
    points = CUBE_LO + surf * (CUBE_HI - CUBE_LO)
    model = Model3D(True, "exact", CAM, poses, points, {})
    for rec, frames in poses.items():
        for f, T in frames.items():
            uv, z = project(CAM, T, points)
            model.observations[(rec, f)] = (np.arange(len(points)), np.arange(len(points)))
    return model, points


def _orbit(angle_deg: float, radius: float = 1.0, height: float = 0.6) -> np.ndarray:
    a = np.radians(angle_deg)
    return look_at([radius * np.cos(a), radius * np.sin(a), height], [0, 0, 0.1])


def test_visual_hull_of_a_box_projects_close_to_its_true_silhouette():
    """Masks from views 60° and more apart carve the cube; in a new distant view the hull's
    projection matches the exact silhouette, where a plane-induced warp does not."""
    views = {"auxiliary": {i: _orbit(a) for i, a in enumerate([0, 60, 120, 200, 280])},
             "query": {0: _orbit(160, 0.9, 0.9)}}
    model, points = _cube_model(views)
    conf = colmap.confs["default"]
    hull_views = [("auxiliary", f, None, _cube_mask(T)) for f, T in views["auxiliary"].items()]
    model.object_points = lambda rec, f, kp, mask: np.arange(len(points))  # every point is on the object
    mask, why = colmap.hull_mask(model, colmap.carve_hull(conf, model, hull_views), 0)
    truth = _cube_mask(views["query"][0])
    assert mask is not None and "5 views" in why
    assert iou(mask, truth) > 0.85
    # the best single 2-D warp of the nearest view's mask: the homography of the cube's top face
    top = np.flatnonzero(points[:, 2] == CUBE_HI[2])
    model.object_points = lambda rec, f, kp, mask: top
    plane = colmap.plane_warp(conf, model, "auxiliary", 3, None, _cube_mask(views["auxiliary"][3]), 0)
    assert plane.reliable
    planar_iou = iou(warp_mask(plane.H, _cube_mask(views["auxiliary"][3]), (CAM.width, CAM.height)), truth)
    assert iou(mask, truth) > planar_iou + 0.1


def test_plane_induced_homography_is_exact_for_a_planar_object():
    views = {"auxiliary": {0: _orbit(0)}, "query": {0: _orbit(40, 1.2, 0.8)}}
    hi = CUBE_HI.copy()
    model, points = _cube_model(views)
    top = points[points[:, 2] == hi[2]]  # a flat square: the cube's top face
    model.points = top
    model.object_points = lambda rec, f, kp, mask: np.arange(len(top))
    w = colmap.plane_warp(colmap.confs["default"], model, "auxiliary", 0, None, np.ones((240, 320), bool), 0)
    uv_a, _ = project(CAM, views["auxiliary"][0], top)
    uv_q, _ = project(CAM, views["query"][0], top)
    assert np.abs(w.warp_points(uv_a) - uv_q).max() < 1e-6


def test_auto_falls_back_to_homography_when_the_model_failed():
    rng = np.random.default_rng(0)
    kp_t = rng.uniform(0, [320, 240], (300, 2)).astype(np.float32)
    kp_q = kp_t + [6.0, -4.0]
    matches = np.stack([np.arange(300), np.arange(300)], 1)
    mask = np.zeros((240, 320), bool)
    mask[100:140, 150:200] = True
    failed = Model3D(False, "only 20% of the keyframes registered")
    out = auto.object_warps(colmap.confs["default"], kp_t, kp_q, matches, 0, mask, 0, (320, 240), failed, "auxiliary",
                            colmap.carve_hull(colmap.confs["default"], failed, []))
    assert not out["colmap-plane"].reliable and "20%" in out["colmap-plane"].reason
    assert out["auto"].reliable and out["auto"].reason.startswith("homography-local")
    shifted = np.roll(np.roll(mask, 6, 1), -4, 0)
    assert iou(out["auto"].mask, shifted) > 0.95


def test_reconstruction_of_a_generated_pair_matches_ground_truth(tmp_path):
    """The bundled example (65-69 frames per recording): one model with (nearly) every frame,
    and what the warps use — the rotation between a query frame and its matched frame of another
    recording — within a fraction of a degree of the truth (median; measured 0.15-0.24°)."""
    from pathlib import Path

    pair = Path(__file__).parent.parent / "examples" / "pair_0000"
    meta = json.loads((pair / "meta.json").read_text())
    recs = {r: pair / meta["recordings"][r]["path"] for r in ("query", "auxiliary", "reference")}
    m = chain.main(chain.confs["default"], recs, tmp_path, progress=False)
    model = reconstruct.main(reconstruct.confs["default"], m, tmp_path, PinholeCamera.from_dict(meta["camera"]))
    assert model.ok, model.reason
    gt = json.loads((pair / "gt" / "cameras.json").read_text())
    for rec in recs:
        assert len(model.poses[rec]) >= 0.9 * len(m.frames[rec])
    for target in ("auxiliary", "reference"):
        errors = []
        for fm in m.matches[target]:
            q, t = fm.query, fm.target
            if model.registered("query", q) and model.registered(target, t):
                est = model.poses["query"][q][:3, :3] @ model.poses[target][t][:3, :3].T
                true = np.array(gt["query"][q])[:3, :3] @ np.array(gt[target][t])[:3, :3].T
                errors.append(np.degrees(np.arccos(np.clip((np.trace(est @ true.T) - 1) / 2, -1, 1))))
        assert len(errors) >= 0.9 * len(m.matches[target]) and np.median(errors) < 0.5
    reg = sorted(model.poses["query"])
    again = reconstruct.main(reconstruct.confs["default"], m, tmp_path, PinholeCamera.from_dict(meta["camera"]))
    assert sorted(again.poses["query"]) == reg  # reused from the cache


def test_reconstruction_is_deterministic_and_keyed(tmp_path):
    """Two fresh reconstructions from the same caches register the same frames with the same
    poses and camera; changed intrinsics invalidate the cached model (reconstructed anew)."""
    from pathlib import Path

    pair = Path(__file__).parent.parent / "examples" / "pair_0000"
    recs = {r: pair / f"{r}.mp4" for r in ("query", "auxiliary")}
    m = chain.main(chain.confs["default"], recs, tmp_path, targets=("auxiliary",), progress=False)
    conf = dict(reconstruct.confs["default"], keyframes=16)
    first = reconstruct.main(conf, m, tmp_path / "first")
    second = reconstruct.main(conf, m, tmp_path / "second")
    assert first.ok, first.reason
    assert {r: sorted(p) for r, p in first.poses.items()} == {r: sorted(p) for r, p in second.poses.items()}
    assert first.camera.to_dict() == second.camera.to_dict()
    for rec, poses in first.poses.items():
        for i, T in poses.items():
            np.testing.assert_allclose(T, second.poses[rec][i], atol=1e-9)
    stamp = (tmp_path / "first" / "colmap" / "model.json").stat().st_mtime_ns
    assert reconstruct.main(conf, m, tmp_path / "first").camera.to_dict() == first.camera.to_dict()
    assert (tmp_path / "first" / "colmap" / "model.json").stat().st_mtime_ns == stamp  # reused
    fixed = PinholeCamera(250.0, 250.0, 159.5, 119.5, *m.frames["query"].size)
    rebuilt = reconstruct.main(conf, m, tmp_path / "first", fixed)
    assert rebuilt.camera.fx == 250.0 and (tmp_path / "first" / "colmap" / "model.json").stat().st_mtime_ns != stamp


def test_reference_views_are_placed_in_the_query_and_auxiliary_model(tmp_path):
    """The view-coverage stage places the reference's keyframes into a model built without them: against the
    exact poses, their rotations relative to the query's and their positions (the model aligned to the truth
    by its query and auxiliary cameras) are right; a second call reads them back from the cache."""
    from pathlib import Path

    from skimage.transform import SimilarityTransform

    from annotator.reconstruction import coverage

    pair = Path(__file__).parent.parent / "examples" / "pair_0000"
    meta = json.loads((pair / "meta.json").read_text())
    recs = {r: pair / meta["recordings"][r]["path"] for r in ("query", "auxiliary")}
    m = chain.main(chain.confs["default"], recs, tmp_path, targets=("auxiliary",), progress=False)
    model = reconstruct.main(reconstruct.confs["default"], m, tmp_path, PinholeCamera.from_dict(meta["camera"]))
    assert model.ok, model.reason
    conf = dict(coverage.confs["default"], keyframes=12)

    def describe():
        return chain.describe(chain.confs["default"], "reference-keyframes", pair / "reference.mp4", tmp_path,
                              {"keyframes": conf["keyframes"]})

    views = coverage.main(conf, model, m, "reference", describe, tmp_path)
    # measured: 9 of 12 placed on one machine, 8 on another machine and install; the others
    # face away from the query's views. Whether a share is usable is ViewCoverage's rule, tested on its own.
    assert len(views.keyframes) == 12 and len(views.poses) >= 6
    gt = json.loads((pair / "gt" / "cameras.json").read_text())
    ref_frames = json.loads((tmp_path / "frames" / "reference-keyframes" / "index.json").read_text())["source_indices"]

    def centre(T):
        return -T[:3, :3].T @ T[:3, 3]

    known = [(rec, f) for rec in recs for f in model.poses[rec]]
    source = {rec: m.frames[rec].source_indices for rec in recs}

    def angle(R):
        return np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))

    def truth(rec, f):
        return np.array(gt[rec][source[rec][f]])[:3, :3]

    # the placement is judged through the model: where the model itself is bent (its own cameras' relative rotations
    # against the exact ones, median above 2 deg, beyond the placement's median bar of 1.5 deg below), no placement
    # can pass, and that is the reconstruction's fault: reported as such rather than blamed on the placement
    bend = np.median([angle(model.poses[r1][f1][:3, :3] @ model.poses[r2][f2][:3, :3].T
                            @ (truth(r1, f1) @ truth(r2, f2).T).T)
                      for k, (r1, f1) in enumerate(known[::3]) for r2, f2 in known[::3][k + 1:]])
    if bend > 2.0:
        pytest.skip(f"the example's reconstruction is bent on this machine (median relative rotation error of its "
                    f"cameras {bend:.1f} deg > 2): the placement cannot be judged against the exact poses")
    to_truth = SimilarityTransform.from_estimate(np.array([centre(model.poses[r][f]) for r, f in known]),
                                                 np.array([centre(np.array(gt[r][source[r][f]])) for r, f in known]))
    rotation_errors, position_errors = [], []
    q = sorted(model.poses["query"])[len(model.poses["query"]) // 2]
    true_q = np.array(gt["query"][source["query"][q]])
    for f, T in views.poses.items():
        true = np.array(gt["reference"][ref_frames[f]])
        est_rel, true_rel = model.poses["query"][q][:3, :3] @ T[:3, :3].T, true_q[:3, :3] @ true[:3, :3].T
        rotation_errors.append(np.degrees(np.arccos(np.clip((np.trace(est_rel @ true_rel.T) - 1) / 2, -1, 1))))
        position_errors.append(np.linalg.norm(to_truth(centre(T)[None])[0] - centre(true)))
    # what the test of an object's place needs: 1.5° is 7.5 px of this 320-px, 60° view, below an object's size
    # (measured on one machine: median 0.72°, worst 2.0°, positions median 4.7 cm, worst 6.7 cm, in a 4-6 m room; on
    # another machine and install, median 1.12°, worst 2.6°, positions median 4.5 cm, worst 5.9 cm)
    assert np.median(rotation_errors) < 1.5 and max(rotation_errors) < 3.0 and np.median(position_errors) < 0.1
    cache = tmp_path / "coverage" / "reference.npz"
    stamp = cache.stat().st_mtime_ns
    again = coverage.main(conf, model, m, "reference", describe, tmp_path)
    assert cache.stat().st_mtime_ns == stamp and sorted(again.poses) == sorted(views.poses)
    for f in views.poses:
        np.testing.assert_allclose(again.poses[f], views.poses[f])


def test_discs_are_the_union_of_drawn_circles():
    """The hull's projection splats its voxels with one dilation per radius: the pixels must be exactly
    those of drawing every disc, also for discs cut by the frame's border."""
    import cv2
    import numpy as np

    from annotator.warps.colmap import discs

    rng = np.random.default_rng(0)
    centres = np.concatenate([rng.uniform(-12, 172, (400, 2)) * [1, 0.75], [[2.5, 3.5], [-4.0, 60.0]],
                              [[80.0, 60.0], [-150.0, 30.0], [200.0, 200.0]]])
    radii = np.concatenate([rng.integers(1, 7, 400), [3, 6], [40, 170, 1500]])  # the last: voxels near the camera
    drawn = np.zeros((120, 160), np.uint8)
    for (u, v), r in zip(centres, radii):
        cv2.circle(drawn, (int(round(u)), int(round(v))), int(r), 1, -1)
    assert np.array_equal(discs(centres, radii, (120, 160)), drawn.astype(bool))


def test_a_failed_reconstruction_is_told_in_the_tools_words_not_colmaps_log(tmp_path, capfd):
    """Photographs of unrelated noise cannot be reconstructed: the model says why (its reason) and COLMAP's own
    ERROR line ("Failed to create any sparse model") never reaches the terminal; --verbose shows it."""
    import cv2

    rng = np.random.default_rng(0)
    recs = {}
    for name in ("query", "auxiliary"):
        folder = tmp_path / name
        folder.mkdir()
        for i in range(4):
            noise = cv2.GaussianBlur(rng.integers(0, 256, (120, 160, 3), dtype=np.uint8), (0, 0), 1.5)
            cv2.imwrite(str(folder / f"{i:02d}.png"), noise)
        recs[name] = folder
    m = chain.main(chain.confs["default"], recs, tmp_path / "work", targets=("auxiliary",), progress=False)
    capfd.readouterr()
    model = reconstruct.main(reconstruct.confs["default"], m, tmp_path / "quiet")
    assert not model.ok and "COLMAP found no initial pair" in model.reason
    assert "sparse model" not in capfd.readouterr().err
    reconstruct.main(reconstruct.confs["default"], m, tmp_path / "verbose", verbose=True)
    assert "Failed to create any sparse model" in capfd.readouterr().err


def test_a_disappeared_objects_hull_is_carved_once_for_all_its_query_frames(tmp_path, monkeypatch):
    """Union carves each disappeared object's hull on first use and projects that one into every query frame and
    source (the carve does not depend on them): the bundled example with its prompts, warp colmap."""
    from pathlib import Path

    from pipelines.pair import pipeline

    example = Path(__file__).parent.parent / "examples" / "pair_0000"
    carved, projected = [], []
    carve, project_hull = colmap.carve_hull, colmap.hull_mask
    monkeypatch.setattr(colmap, "carve_hull", lambda *a: carved.append(carve(*a)) or carved[-1])
    monkeypatch.setattr(colmap, "hull_mask", lambda model, hull, q: projected.append(hull) or
                        project_hull(model, hull, q))
    inputs = pipeline.Inputs.for_generated_pair(example, prompts=example / "prompts.json", proposals=False)
    result = pipeline.main(pipeline.make_conf("default", "colmap"), inputs, tmp_path / "run", progress=False)
    disappeared = [o for o in result.summary["per_object"].values() if o["kind"] == "disappeared"]
    assert disappeared and 0 < len(carved) <= len(disappeared)
    assert any(h is not None for h, _ in carved)
    assert len(projected) > 5 * len(carved) and all(any(h is c for c in carved) for h in projected)
