"""The renderer against an independent brute-force ray caster."""

import numpy as np
import pytest

from annotator.geometry import PinholeCamera, look_at
from annotator.synth import generate, trajectory
from annotator.synth.primitives import box
from annotator.synth.render import Lighting, SceneGeometry, rasterize, shade
from annotator.synth.textures import TextureBank
from raycast import raycast


@pytest.fixture(scope="module")
def room():
    return generate.build_scene(generate.make_conf("default"), seed=11, index=0).room


def _views(room, n=4):
    rng = np.random.default_rng(2)
    spec = trajectory.random_path(rng, room.size, 240)
    return trajectory.poses(spec, n)


@pytest.mark.parametrize("state", ["reference", "query", "auxiliary"])
def test_depth_and_instances_equal_ray_casting(room, state):
    camera = PinholeCamera.from_fov(160, 120, 60)
    solids = room.solids(state)
    geometry = SceneGeometry(solids)
    for pose in _views(room):
        buf = rasterize(camera, pose, geometry)
        depth, inst = raycast(camera, pose, solids)
        assert np.isfinite(buf.depth).all(), "closed room: every pixel sees a surface"
        assert np.array_equal(buf.instance, inst)
        np.testing.assert_allclose(buf.depth, depth, rtol=1e-9, atol=1e-9)


def test_near_plane_clipping_against_ray_casting(room):
    """A camera 10 cm from a wall, looking along it: floor, wall and ceiling polygons all cross
    the near plane and must be clipped, not dropped or mirrored."""
    camera = PinholeCamera.from_fov(160, 120, 90)
    eye = np.array([1.0, 0.1, 1.6])
    pose = look_at(eye, eye + [1.0, 0.05, -0.3])
    solids = room.solids("query")
    buf = rasterize(camera, pose, SceneGeometry(solids))
    depth, inst = raycast(camera, pose, solids)
    assert np.array_equal(buf.instance, inst)
    np.testing.assert_allclose(buf.depth, depth, rtol=1e-9, atol=1e-9)


def test_compositing_extra_solids_equals_rendering_them_together(room):
    camera = PinholeCamera.from_fov(160, 120, 60)
    pose = _views(room, 2)[1]
    extra = room.objects_only_in_auxiliary("query")
    buf = rasterize(camera, pose, SceneGeometry(room.solids("query")))
    rasterize(camera, pose, SceneGeometry(extra), into=buf)
    full = rasterize(camera, pose, SceneGeometry(room.solids("auxiliary")))
    assert np.array_equal(buf.instance, full.instance)
    np.testing.assert_array_equal(buf.depth, full.depth)


def test_texturing_is_perspective_correct():
    """A checkerboard plane seen at a grazing angle: each pixel's colour must be the texel its
    exact ray–plane intersection falls in (affine screen-space interpolation would shift it)."""
    bank = TextureBank()
    board = np.zeros((8, 8, 3), np.float32)
    board[(np.arange(8)[:, None] + np.arange(8)[None]) % 2 == 1] = 1.0
    tex = bank.add(np.kron(board, np.ones((16, 16, 1), np.float32)))  # 128 px, 16 px squares
    plane = box(1, [0, 2.0, 0], [4.0, 4.0, 0.001], 0.0, tex, texels_per_m=(128 / 4.0, 128 / 4.0))
    camera = PinholeCamera.from_fov(200, 150, 70)
    pose = look_at([0.3, -0.5, 0.6], [0.0, 2.5, 0.0])
    buf = rasterize(camera, pose, SceneGeometry([plane]))
    light = Lighting(ambient=1.0, sun=0.0, lamp=0.0)
    rgb = shade(buf, camera, pose, bank, light)
    # ground truth: intersect rays with the plane z = 0.0005 analytically
    rays = camera.pixel_rays() @ pose[:3, :3]  # world directions (per unit camera z)
    centre = -pose[:3, :3].T @ pose[:3, 3]
    s = (0.0005 - centre[2]) / rays[..., 2]
    p = centre + s[..., None] * rays
    face = plane.faces[4]
    u = (p - face.origin) @ face.axis_u * face.texels_per_m[0]
    v = (p - face.origin) @ face.axis_v * face.texels_per_m[1]
    expected = ((np.floor(u / 16) + np.floor(v / 16)) % 2).astype(np.float32)
    # away from the square borders bilinear filtering equals the nearest texel
    interior = (buf.instance == 1) & (np.abs((u % 16) - 8) < 7) & (np.abs((v % 16) - 8) < 7)
    assert interior.sum() > 2000
    np.testing.assert_allclose(rgb[..., 0][interior], expected[interior], atol=1e-5)
