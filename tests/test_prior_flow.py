"""The classical prior flow (ORB → homography → DIS) and VSCDNet's search around it."""

import cv2
import numpy as np
import pytest
import torch

from annotator.warps.homography import warp_points
from vscd_model import transforms
from vscd_model.modeling.small_encoder import SmallConvEncoder
from vscd_model.modeling.vscdnet import HeadConf, VSCDNet
from vscd_model.prior_flow import FlowPrior, confs

SIZE = 256


def textured(seed: int) -> np.ndarray:
    """A cluttered RGB image: rectangles and discs of random colours on a noisy gradient."""
    rng = np.random.default_rng(seed)
    img = (np.linspace(40, 200, SIZE)[None, :, None] + rng.normal(0, 8, (SIZE, SIZE, 3))).clip(0, 255)
    img = img.astype(np.uint8)
    for _ in range(60):
        c = tuple(int(v) for v in rng.integers(0, 256, 3))
        x, y = (int(v) for v in rng.integers(0, SIZE, 2))
        r = int(rng.integers(4, 18))
        if rng.random() < 0.5:
            cv2.rectangle(img, (x - r, y - r), (x + r, y + r // 2), c, -1)
        else:
            cv2.circle(img, (x, y), r, c, -1)
    return img


def similarity(angle_deg: float, scale: float, tx: float, ty: float) -> np.ndarray:
    M = cv2.getRotationMatrix2D((SIZE / 2, SIZE / 2), angle_deg, scale)
    M[:, 2] += (tx, ty)
    return np.vstack([M, [0, 0, 1]])


def exact_flow(H_query_to_ref: np.ndarray) -> np.ndarray:
    ys, xs = np.mgrid[0:SIZE, 0:SIZE]
    grid = np.stack([xs, ys], -1).reshape(-1, 2)
    return (warp_points(H_query_to_ref, grid) - grid).reshape(SIZE, SIZE, 2)


def test_prior_flow_recovers_a_large_viewpoint_change_under_a_lighting_change():
    ref = textured(0)
    H = similarity(6.0, 1.08, 21.0, -14.0)  # query pixel → reference pixel: ~25 px, 3 tokens at stride 8
    query = cv2.warpPerspective(ref, H, (SIZE, SIZE), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    query = np.clip(query.astype(np.float32) * 0.75 + 20, 0, 255).astype(np.uint8)  # darker, lifted
    prior = FlowPrior(ref[None]).set_query(query[None])
    truth = exact_flow(H)
    inside = np.zeros((SIZE, SIZE), bool)
    inside[40:-40, 40:-40] = True
    est = prior.homography(0, 0)
    assert est is not None
    assert np.abs(exact_flow(est) - truth)[inside].max() < 1.5
    flow = prior(np.array([0]), np.array([0]))[0].numpy().transpose(1, 2, 0)
    err = np.linalg.norm(flow - truth, axis=-1)[inside]
    assert np.median(err) < 0.75 and np.linalg.norm(truth, axis=-1)[inside].mean() > 15


def test_without_a_homography_the_prior_is_dis_from_zero_and_no_flow_for_identical_frames():
    frame = textured(1)
    prior = FlowPrior(frame[None]).set_query(np.zeros_like(frame)[None])  # a black query: no features
    assert prior.homography(0, 0) is None
    same = FlowPrior(frame[None]).set_query(frame[None])
    assert np.abs(same.flow(0, 0)).max() < 0.5


def test_frames_must_be_the_models_square_frames():
    with pytest.raises(ValueError, match="square"):
        FlowPrior(np.zeros((2, 64, 80, 3), np.uint8))
    with pytest.raises(ValueError, match="differ"):
        FlowPrior(np.zeros((2, 64, 64, 3), np.uint8)).set_query(np.zeros((1, 32, 32, 3), np.uint8))


def test_vscdnet_searches_its_window_around_the_prior_and_refuses_to_run_without_it():
    torch.manual_seed(0)
    net = VSCDNet(SmallConvEncoder(embed_dim=32, widths=(8, 16, 32), input_size=64),
                  HeadConf(prior_flow=True, pixel_residual=True, decoder_widths=(32, 16, 8))).eval()
    rng = np.random.default_rng(0)
    ref = rng.integers(0, 256, (4, 64, 64, 3), dtype=np.uint8)
    query = rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    shift = torch.zeros(1, 2, 64, 64)
    shift[:, 0], shift[:, 1] = 17.0, -9.0  # pixels: 2.125 and -1.125 tokens

    def constant_prior(q, r):
        return shift.expand(len(q), -1, -1, -1)

    with torch.no_grad():
        out = net(transforms.to_tensor(ref), transforms.to_tensor(query), constant_prior)
        with pytest.raises(ValueError, match="prior"):
            net(transforms.to_tensor(ref), transforms.to_tensor(query))
    assert torch.allclose(out.prior[:, 0], torch.full_like(out.prior[:, 0], 17 / 8))
    assert torch.allclose(out.prior[:, 1], torch.full_like(out.prior[:, 1], -9 / 8))
    window = net.conf.window // 2
    assert (out.displacement - out.prior).abs().max() <= window + 1e-5
    assert (out.displacement - out.prior).abs().max() > 1e-3  # the learned refinement moves it


def test_the_prior_path_stays_finite_under_bfloat16_autocast():
    torch.manual_seed(0)
    net = VSCDNet(SmallConvEncoder(embed_dim=32, widths=(8, 16, 32), input_size=64),
                  HeadConf(prior_flow=True, pixel_residual=True, match_channels=8, decoder_widths=(32, 16, 8))).eval()
    rng = np.random.default_rng(1)
    ref = rng.integers(0, 256, (4, 64, 64, 3), dtype=np.uint8)
    query = rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = net(transforms.to_tensor(ref) * 50, transforms.to_tensor(query) * 50, FlowPrior(ref).set_query(query))
    assert torch.isfinite(out.logits.float()).all() and torch.isfinite(out.displacement.float()).all()


def test_threads_give_the_same_flows_as_one():
    frames = np.stack([textured(seed) for seed in range(4)])
    query = np.stack([cv2.warpAffine(f, similarity(3.0, 1.02, 9.0, 4.0)[:2], (SIZE, SIZE)) for f in frames[:3]])
    qi, ri = np.array([0, 0, 1, 2, 2]), np.array([0, 1, 1, 2, 3])
    one = FlowPrior(frames, {"workers": 1}).set_query(query)(qi, ri)
    two = FlowPrior(frames, {"workers": 2}).set_query(query)(qi, ri)
    assert torch.equal(one, two) and one.abs().max() > 1


def test_flows_on_a_coarser_grid_are_the_same_flows_in_its_pixels():
    frames = np.stack([textured(seed) for seed in range(2)])
    query = np.stack([cv2.warpAffine(f, similarity(3.0, 1.02, 9.0, 4.0)[:2], (SIZE, SIZE)) for f in frames])
    n = confs["default"]["flow_size"]
    full = FlowPrior(frames).set_query(query)(np.array([0, 1]), np.array([0, 1])).numpy()
    coarse = FlowPrior(frames, out_size=n).set_query(query)(np.array([0, 1]), np.array([0, 1])).numpy()
    assert coarse.shape == (2, 2, n, n) and full.shape == (2, 2, SIZE, SIZE)
    pooled = full.reshape(2, 2, n, SIZE // n, n, SIZE // n).mean((3, 5)) / (SIZE / n)
    err = np.abs(pooled - coarse)[..., 2:-2, 2:-2]  # (bilinear up, then area down, is not exactly identity)
    assert np.percentile(err, 99) < 0.05 and err.max() < 1


def test_a_half_resolution_residual_model_takes_priors_of_any_size():
    torch.manual_seed(0)
    net = VSCDNet(SmallConvEncoder(embed_dim=32, widths=(8, 16, 32), input_size=64),
                  HeadConf(prior_flow=True, pixel_residual=True, residual_scale=2, decoder_widths=(32, 16, 8))).eval()
    assert net.flow_size(64) == 32
    rng = np.random.default_rng(0)
    ref = rng.integers(0, 256, (4, 64, 64, 3), dtype=np.uint8)
    query = rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    for side in (64, 32):  # the frames' pixels, or the model's own 32² flow grid (in its pixels)
        shift = torch.zeros(1, 2, side, side)
        shift[:, 0], shift[:, 1] = 17.0 * side / 64, -9.0 * side / 64
        with torch.no_grad():
            out = net(transforms.to_tensor(ref), transforms.to_tensor(query),
                      lambda q, r, shift=shift: shift.expand(len(q), -1, -1, -1))
        assert out.logits.shape == (2, 1, 64, 64)
        assert torch.allclose(out.prior[:, 0], torch.full_like(out.prior[:, 0], 17 / 8))
        assert torch.allclose(out.prior[:, 1], torch.full_like(out.prior[:, 1], -9 / 8))
    with pytest.raises(ValueError, match="residual_scale"):
        VSCDNet(SmallConvEncoder(embed_dim=32, widths=(8, 16, 32), input_size=64), HeadConf(residual_scale=3))


def test_the_prior_records_which_pairs_a_homography_aligned():
    frame = textured(1)
    prior = FlowPrior(frame[None]).set_query(np.stack([frame, np.zeros_like(frame)]))  # the second: no features
    prior(np.array([0, 1]), np.array([0, 0]))
    assert prior.reliable == {(0, 0): True, (1, 0): False}
    assert prior.set_query(frame[None]).reliable == {}  # a new query set forgets the old pairs
