"""Frame matching and homography warps."""

import numpy as np
import pytest

from annotator.matching import align, chain, match
from annotator.synth import groundtruth
from annotator.warps import homography as hg


@pytest.mark.parametrize("sizes", [(2048, 2048), (700, 1300), (2, 5)])
def test_descriptor_matches_are_the_mutual_nearest_neighbours_that_pass_the_ratio_test(sizes):
    """Against the definition written out (NumPy's argmax along either axis; on a tie the first index): the same
    pairs, for capped square feature counts, uneven ones, tied descriptors and the smallest sets."""
    rng = np.random.default_rng(1)
    n0, n1 = sizes
    d1 = rng.normal(size=(n1, 128)).astype(np.float32)
    d0 = np.concatenate([d1[: n0 // 2] + 0.2 * rng.normal(size=(n0 // 2, 128)), rng.normal(size=(n0 - n0 // 2, 128))])
    d0 = d0.astype(np.float32)
    d0[1] = d0[0]  # two query descriptors alike: they tie for their nearest neighbour
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    conf = match.confs["mnn-ratio"]
    sim = d0 @ d1.T
    nn01, nn10 = sim.argmax(1), sim.argmax(0)
    order = np.sort(sim, 1)
    dist = np.sqrt(np.maximum(2 - 2 * order[:, ::-1][:, :2], 0))
    keep = [i for i in range(n0) if nn10[nn01[i]] == i and dist[i, 0] < conf["ratio"] * max(dist[i, 1], 1e-9)]
    got = match.match_descriptors(conf, d0, d1)
    np.testing.assert_array_equal(got, np.array([[i, nn01[i]] for i in keep], np.int64).reshape(-1, 2))
    if n0 > 10:
        assert len(got) > n0 // 4 and 1 not in got[:, 0]  # the later of the tied pair is never mutual


def test_homography_is_recovered_from_noisy_matches_with_outliers():
    rng = np.random.default_rng(0)
    H = np.array([[1.05, 0.04, 12.0], [-0.03, 0.97, -7.0], [1e-4, -5e-5, 1.0]])
    src = rng.uniform(0, [320, 240], (200, 2))
    dst = hg.warp_points(H, src) + rng.normal(0, 0.3, (200, 2))
    dst[:60] = rng.uniform(0, [320, 240], (60, 2))  # 30 % outliers
    w = hg.estimate(src, dst, hg.confs["global"], (320, 240))
    assert w.reliable and 130 <= w.inliers <= 145
    grid = np.stack(np.meshgrid(np.arange(0, 320, 40), np.arange(0, 240, 40)), -1).reshape(-1, 2)
    assert np.abs(w.warp_points(grid) - hg.warp_points(H, grid)).max() < 1.0


def test_warp_image_mask_and_points_share_one_pixel_convention():
    """A pure translation by whole pixels moves image, mask and points identically."""
    H = np.array([[1.0, 0, 7.0], [0, 1.0, 3.0], [0, 0, 1.0]])
    img = np.random.default_rng(0).integers(0, 255, (60, 80, 3), np.uint8)
    mask = img[..., 0] > 128
    w = hg.Warp("homography-global", H, 100, True, "test")
    np.testing.assert_array_equal(w.warp_image(img, (80, 60))[3:, 7:], img[:-3, :-7])
    np.testing.assert_array_equal(w.warp_mask(mask, (80, 60))[3:, 7:], mask[:-3, :-7])
    np.testing.assert_allclose(w.warp_points([[10, 20]]), [[17, 23]])


def test_warp_mask_and_points_agree():
    H = np.array([[1.0, 0, 20.25], [0, 1.0, -10.0], [0, 0, 1.0]])  # sub-pixel: area is kept
    mask = np.zeros((120, 160), bool)
    mask[30:60, 40:90] = True
    out = hg.warp_mask(H, mask, (160, 120))
    ys, xs = np.nonzero(out)
    c = hg.warp_points(H, [[np.mean(np.nonzero(mask)[1]), np.mean(np.nonzero(mask)[0])]])[0]
    assert abs(xs.mean() - c[0]) < 0.6 and abs(ys.mean() - c[1]) < 0.6
    assert out.sum() == mask.sum()


@pytest.mark.parametrize("H,why", [
    (np.diag([-1.0, 1.0, 1.0]) @ np.array([[1, 0, -300.0], [0, 1, 0], [0, 0, 1]]), "orientation-reversing"),
    (np.diag([0.05, 0.05, 1.0]), "extreme scale"),
    (np.array([[1.0, 0, 0], [0, 1.0, 0], [-0.01, 0, 1.0]]), "horizon"),
])
def test_degenerate_homographies_are_rejected_with_a_reason(H, why):
    rng = np.random.default_rng(1)
    src = rng.uniform(0, [320, 240], (100, 2))
    assert why in hg._degeneracy(H, (0, 0, 319, 239), (320, 240))
    with np.errstate(all="ignore"):
        dst = hg.warp_points(H, src)
    ok = np.isfinite(dst).all(1)
    w = hg.estimate(src[ok], dst[ok], hg.confs["global"], (320, 240))
    assert not w.reliable and w.reason


def test_too_few_or_clustered_matches_are_unreliable():
    rng = np.random.default_rng(2)
    src = rng.uniform(100, 104, (40, 2))  # all inliers in a 4 px patch
    w = hg.estimate(src, src + 5, hg.confs["global"], (320, 240))
    assert not w.reliable and "spread" in w.reason
    w = hg.estimate(src[:5], src[:5] + 5, hg.confs["global"], (320, 240))
    assert not w.reliable and "too few" in w.reason


def test_viterbi_prefers_a_consistent_path_over_a_lone_outlier():
    cands = [np.array([0, 40]), np.array([1, 41]), np.array([2, 70]), np.array([3, 43])]
    scores = [np.array([80, 10]), np.array([80, 10]), np.array([60, 75]), np.array([80, 10])]
    path = align.viterbi(cands, scores, align.confs["viterbi"], step=1.0)
    assert [int(c[k]) for c, k in zip(cands, path)] == [0, 1, 2, 3]


def test_frame_matching_on_a_generated_pair(clean_pair, tmp_path):
    """Query frames are matched within the ground truth's best-overlap neighbourhood of the
    auxiliary recording (a path like the query's)."""
    meta = __import__("json").loads((clean_pair / "meta.json").read_text())
    recs = {r: clean_pair / meta["recordings"][r]["path"] for r in ("query", "auxiliary", "reference")}
    m = chain.main(chain.confs["default"], recs, tmp_path, progress=False)
    nbh = groundtruth.neighbourhoods(groundtruth.overlap_matrix(clean_pair, "query", "auxiliary"))
    correct = [fm.target in n for fm, n in zip(m.matches["auxiliary"], nbh)]
    assert np.mean(correct) >= 0.95
    # cost grows linearly: a bounded number of verifications per query frame
    assert len(m.verifiers["auxiliary"].cache) <= 12 * len(m.frames["query"])
    # a rerun reuses the caches: the same matches, without verifying anything again
    again = chain.main(chain.confs["default"], recs, tmp_path, progress=False)
    assert again.matches["auxiliary"] == m.matches["auxiliary"]
    assert len(again.verifiers["auxiliary"].cache) == 0


def test_overlap_ground_truth_is_highest_for_the_same_pose(clean_pair):
    ov = groundtruth.overlap_matrix(clean_pair, "query", "query")
    assert np.allclose(np.diag(ov), ov.max(1))
    assert np.diag(ov).min() > 0.95


def test_cli_match_on_real_tum_frames(tmp_path, capsys, real_data):
    """TUM fr3 office, odd frames against even ones: the true match of frame 2k+1 is 2k or 2k+2."""
    import json
    import os

    from annotator.cli import main as cli

    src = real_data / "tum_fr3_long_office"
    frames = sorted(p for p in src.iterdir() if p.suffix == ".jpg")
    for parity in ("even", "odd"):
        (tmp_path / parity).mkdir()
    for k, f in enumerate(frames):
        os.symlink(f, tmp_path / ("even" if k % 2 == 0 else "odd") / f.name)
    assert cli(["-q", "match", "--query", str(tmp_path / "odd"), "--target", str(tmp_path / "even"),
                "--out", str(tmp_path / "out"), "--json", "--reconstruct", "--intrinsics",
                "535.4,539.2,320.1,247.6"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rows = result["matches"]
    rec = result["reconstruction"]
    assert rec["ok"] and rec["registered"] == rec["frames"]  # every real frame registered
    assert len(rows) == len(frames) // 2
    for r in rows:  # folder positions: odd k is frame 2k+1; even j is frame 2j
        assert r["target_frame"] in (r["query_frame"], r["query_frame"] + 1) and not r["flagged"]


def test_recordings_of_different_sizes_are_refused(tmp_path, capsys):
    import cv2

    from annotator.cli import main as cli

    for name, size in (("a", (64, 48)), ("b", (80, 60))):
        (tmp_path / name).mkdir()
        for i in range(3):
            cv2.imwrite(str(tmp_path / name / f"{i}.png"), np.random.default_rng(i).integers(0, 255, (*size[::-1], 3),
                                                                                             np.uint8))
    assert cli(["-q", "match", "--query", str(tmp_path / "a"), "--target", str(tmp_path / "b"), "--out",
                str(tmp_path / "o")]) == 2
    assert "different working sizes" in capsys.readouterr().err


def test_a_changed_input_recomputes_exactly_the_stages_after_it(clean_pair, tmp_path):
    """Every stage of the chain is a keyed file: rerun with the same inputs writes nothing; a
    changed target recording recomputes its frames and features, the shared vocabulary and the
    matches, not the query's frames and features; changed matching settings recompute only the
    matches."""
    import shutil

    recs = {"query": clean_pair / "query", "auxiliary": tmp_path / "aux"}
    shutil.copytree(clean_pair / "auxiliary", recs["auxiliary"])
    out = tmp_path / "out"
    artefacts = {"frames query": "frames/query/index.json", "frames auxiliary": "frames/auxiliary/index.json",
                 "features query": "features/query/index.json", "features auxiliary": "features/auxiliary/index.json",
                 "retrieval": "retrieval/index.json", "matches": "matches/query_to_auxiliary.json"}

    def stamps():
        return {k: (out / p).stat().st_mtime_ns for k, p in artefacts.items()}

    conf = chain.confs["default"]
    chain.main(conf, recs, out, targets=("auxiliary",), progress=False)
    first = stamps()
    chain.main(conf, recs, out, targets=("auxiliary",), progress=False)
    assert stamps() == first
    frames = sorted((recs["auxiliary"]).iterdir())
    frames[-1].unlink()  # the auxiliary recording changes: one frame fewer
    chain.main(conf, recs, out, targets=("auxiliary",), progress=False)
    second = stamps()
    assert {k for k in artefacts if second[k] != first[k]} == {"frames auxiliary", "features auxiliary", "retrieval",
                                                               "matches"}
    stricter = dict(conf, matches=dict(conf["matches"], neighbour_frames=1))
    chain.main(stricter, recs, out, targets=("auxiliary",), progress=False)
    third = stamps()
    assert {k for k in artefacts if third[k] != second[k]} == {"matches"}
