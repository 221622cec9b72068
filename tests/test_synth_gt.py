"""The generator's ground truth is right, not merely present."""

import json

import numpy as np
import pytest

from annotator.geometry import PinholeCamera, backproject_depth, project
from annotator.io.labels import LabelSet
from annotator.io.recording import open_recording
from annotator.synth import generate
from conftest import CLEAN, load_meta, read_png
from raycast import raycast


def _scene(pair):
    meta = load_meta(pair)
    return meta, generate.build_scene(meta["conf"], meta["seed"], meta["pair"])


def _frames(pair, rec):
    meta = load_meta(pair)
    return dict(open_recording(pair / meta["recordings"][rec]["path"]).frames())


def _depth(pair, rec, i):
    return read_png(pair / "gt" / "depth" / rec / f"{i:06d}.png").astype(float) / 1000.0


def _instance(pair, rec, i):
    return read_png(pair / "gt" / "instance" / rec / f"{i:06d}.png").astype(np.int32)


def test_labels_equal_independent_ray_casting_of_the_all_objects_state(clean_pair):
    """GT change mask of query frame t = pixels where a ray cast from the query camera into the
    auxiliary (all-objects) state first hits a changed object — computed here without the
    renderer. Per-object instance labels must match too."""
    meta, scene = _scene(clean_pair)
    labels = LabelSet.open(clean_pair / "gt")
    changed = {int(k) for k in labels.objects}
    solids = scene.room.solids("auxiliary")
    n = meta["recordings"]["query"]["frames"]
    checked_nonempty = 0
    for t in np.linspace(0, n - 1, 6).round().astype(int):
        _, inst = raycast(scene.camera, scene.poses["query"][t], solids)
        expected = np.where(np.isin(inst, list(changed)), inst, 0)
        assert np.array_equal(labels.instances(t), expected)
        assert np.array_equal(labels.mask(t), expected > 0)
        checked_nonempty += int(expected.any())
    assert checked_nonempty > 0, "the check must see at least one changed object"


def test_object_kinds_and_visibility_per_state(clean_pair):
    """Appeared objects are seen in the query render and never in the reference; disappeared
    ones the other way round; the auxiliary recording sees both."""
    meta, _ = _scene(clean_pair)
    kinds = {o["id"]: o["change"] for o in meta["objects"]}
    appeared = {i for i, k in kinds.items() if k == "appeared"}
    disappeared = {i for i, k in kinds.items() if k == "disappeared"}
    assert appeared and disappeared
    seen = {}
    for rec in ("reference", "query", "auxiliary"):
        ids = set()
        for i in range(meta["recordings"][rec]["frames"]):
            ids |= set(np.unique(_instance(clean_pair, rec, i)).tolist())
        seen[rec] = ids
    assert not seen["query"] & disappeared
    assert not seen["reference"] & appeared
    assert seen["query"] & appeared
    assert seen["reference"] & disappeared
    assert seen["auxiliary"] & appeared and seen["auxiliary"] & disappeared
    labels = json.loads((clean_pair / "gt" / "labels.json").read_text())
    assert {int(k): v["kind"] for k, v in labels["objects"].items()} == {i: k for i, k in kinds.items() if k}


def test_relocations_have_two_distinct_ids_with_one_of_each_kind(clean_pair):
    meta, scene = _scene(clean_pair)
    by_id = {o["id"]: o for o in meta["objects"]}
    relocated = [o for o in meta["objects"] if o["relocation_of"] is not None]
    assert len(relocated) == 2 * meta["changes"]["relocations"]
    for o in relocated:
        twin = by_id[o["relocation_of"]]
        assert twin["relocation_of"] == o["id"] and twin["id"] != o["id"]
        assert {o["change"], twin["change"]} == {"appeared", "disappeared"}
        # same object, moved: same size, different place
        a, b = np.subtract(o["box_max"], o["box_min"]), np.subtract(twin["box_max"], twin["box_min"])
        assert abs(a[2] - b[2]) < 1e-6
        assert not np.allclose(o["box_min"], twin["box_min"])


def test_frames_without_visible_changes_have_empty_masks(clean_pair):
    """A frame's mask is empty exactly when no changed object is visible in the all-objects
    view from the query camera (its instance map, an independent file)."""
    labels = LabelSet.open(clean_pair / "gt")
    changed = [int(k) for k in labels.objects]
    empty = nonempty = 0
    for t in labels.frames:
        visible = np.isin(_instance(clean_pair, "query_auxiliary_state", t), changed)
        assert np.array_equal(labels.mask(t), visible)
        empty += int(not visible.any())
        nonempty += int(visible.any())
    assert nonempty > 0


def _reproject(pair, scene, src_rec, i, dst_rec, j, frames_src, frames_dst, changed):
    """Colours of static surface points seen in src frame i and dst frame j."""
    cam: PinholeCamera = scene.camera
    depth_i = _depth(pair, src_rec, i)
    inst_i = _instance(pair, src_rec, i)
    pts = backproject_depth(cam, scene.poses[src_rec][i], depth_i).reshape(-1, 3)
    uv, z = project(cam, scene.poses[dst_rec][j], pts)
    x, y = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    ok = np.isfinite(z) & (z > 0.1) & (x >= 1) & (x < cam.width - 1) & (y >= 1) & (y < cam.height - 1)
    ok &= ~np.isin(inst_i.ravel(), changed)
    idx = np.flatnonzero(ok)
    depth_j = _depth(pair, dst_rec, j)
    inst_j = _instance(pair, dst_rec, j)
    # visible in j (not occluded): depth agrees, same surface
    visible = ((np.abs(depth_j[y[idx], x[idx]] - z[idx]) < 0.01 * z[idx])
               & (inst_j[y[idx], x[idx]] == inst_i.ravel()[idx]))
    idx = idx[visible]
    # bilinear colour at the exact projected position
    u, v = uv[idx, 0], uv[idx, 1]
    x0, y0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fx, fy = (u - x0)[:, None], (v - y0)[:, None]
    img = frames_dst[j].astype(float)
    col_j = ((img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx) * (1 - fy)
             + (img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx) * fy)
    col_i = frames_src[i].reshape(-1, 3).astype(float)[idx]
    return col_i, col_j


@pytest.mark.parametrize("src_rec,dst_rec", [("query", "query"), ("reference", "query"), ("auxiliary", "query")])
def test_static_pixels_reprojected_with_gt_depth_and_poses_agree_in_colour(clean_pair, src_rec, dst_rec):
    """With lighting identical across recordings (lighting_change 0), a static point has one
    colour wherever it is seen: reprojecting with the stored depth and poses must land on it."""
    assert CLEAN["lighting_change"] == 0
    meta, scene = _scene(clean_pair)
    changed = [o["id"] for o in meta["objects"] if o["change"]]
    fs, fd = _frames(clean_pair, src_rec), _frames(clean_pair, dst_rec)
    n_src, n_dst = len(fs), len(fd)
    pairs = [(i, min(i + 2, n_dst - 1)) for i in range(0, min(n_src, n_dst) - 2, 5)]
    total = 0
    errors = []
    for i, j in pairs:
        ci, cj = _reproject(clean_pair, scene, src_rec, i, dst_rec, j, fs, fd, changed)
        total += len(ci)
        errors.append(np.abs(ci - cj).mean(1))
    err = np.concatenate(errors)
    assert total > 5000, "the views must share enough static surface to test"
    # sampling differs between views (texture filtering at another scale): small residuals only
    assert np.median(err) < 0.5
    assert np.percentile(err, 90) < 2.0


def test_reprojection_check_detects_a_wrong_pose(clean_pair):
    """The colour check above is sensitive: a 5 cm error in one pose breaks its bounds."""
    meta, scene = _scene(clean_pair)
    fq = _frames(clean_pair, "query")
    scene.poses["query"] = scene.poses["query"].copy()
    scene.poses["query"][2, 0, 3] += 0.05
    ci, cj = _reproject(clean_pair, scene, "query", 0, "query", 2, fq, fq, [])
    err = np.abs(ci - cj).mean(1)
    assert np.median(err) > 0.5 or np.percentile(err, 90) > 2.0


def test_depth_maps_are_metric_and_consistent_with_the_scene(clean_pair):
    meta, scene = _scene(clean_pair)
    for rec in ("reference", "query", "auxiliary"):
        d = _depth(clean_pair, rec, 0)
        ray_d, _ = raycast(scene.camera, scene.poses[rec][0], scene.room.solids(rec))
        # stored in millimetres
        assert np.max(np.abs(d - ray_d)) <= 0.0005 + 1e-9


def test_reference_shows_a_place_in_front_of_its_surfaces_and_not_one_behind_a_wall(clean_pair):
    """An appeared object's place counts as shown by the reference where some reference frame sees its centre
    unoccluded: halfway to the farthest surface of a reference frame it is, beyond that surface (outside the
    room, behind its wall for every camera) it is not; a disappeared object is in the reference."""
    from annotator.geometry import camera_centre
    from annotator.synth.groundtruth import reference_shows

    meta = load_meta(clean_pair)
    cams = json.loads((clean_pair / "gt" / "cameras.json").read_text())
    pose = np.array(cams["reference"][0])
    depth = _depth(clean_pair, "reference", 0)
    far = backproject_depth(PinholeCamera.from_dict(cams["camera"]), pose, depth)[
        np.unravel_index(np.argmax(depth), depth.shape)]
    eye = camera_centre(pose)
    places = {"halfway": eye + 0.5 * (far - eye), "beyond": eye + 1.5 * (far - eye)}
    objects = [o for o in meta["objects"] if o["change"] == "disappeared"]
    assert objects, "the pair must hold a disappeared object"
    objects += [{"id": 900 + n, "change": "appeared", "box_min": (p - 0.01).tolist(), "box_max": (p + 0.01).tolist()}
                for n, p in enumerate(places.values())]
    shown = reference_shows(clean_pair, dict(meta, objects=objects))
    assert shown[900] and not shown[901]
    assert all(shown[o["id"]] for o in objects[:-2])
