"""VSCDNet's components: candidate sets, local correspondence, confidences, fusion, the whole
forward pass (gradients, mixed precision, ablation switches) and the SAM ViT-B loader."""

import copy

import pytest
import torch

from annotator.errors import InputError
from vscd_model.modeling.candidates import CandidateConf, candidate_sets, matched_segments
from vscd_model.modeling.correspondence import expected_displacement, local_correlation, patch_confidence, warp
from vscd_model.modeling.small_encoder import SmallConvEncoder
from vscd_model.modeling.vscdnet import HeadConf, Switches, VSCDNet, fuse


def test_segments_follow_near_diagonal_progress_and_cover_every_frame():
    conf = CandidateConf(delta=1, min_length=2, max_length=3)
    top1 = [0, 1, 2, 3, 4, 20, 9, 10, 11]
    scores = [1.0] * len(top1)
    # 0-4 progress by 1 (split at max_length 3), 20 jumps (singleton), 9-11 progress again
    assert matched_segments(top1, scores, conf) == [(0, 2), (3, 4), (5, 5), (6, 8)]
    split = matched_segments(top1, [1, 1, 0.1, 1, 1, 1, 1, 1, 1], CandidateConf(delta=1, min_length=2, split_below=0.5))
    assert (0, 1) in split and (2, 4) in split


def _matching(T=6, R=10, seed=0):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(T, R, generator=g)
    return A, torch.softmax(A / 0.5, 1)


def test_candidate_set_size_follows_k_and_the_cap():
    A, P = _matching()
    for k in (1, 2, 3, 5):
        sets = candidate_sets(P, A, CandidateConf(top_k=k, max_candidates=6))
        ranked = torch.argsort(P, 1, descending=True)
        for t, s in enumerate(sets):
            top = ranked[t, :k].tolist()
            assert set(top) <= set(s) and len(s) <= k + 1 and len(set(s)) == len(s)
    capped = candidate_sets(P, A, CandidateConf(top_k=8, max_candidates=3))
    assert all(len(s) == 3 for s in capped)
    small, large = candidate_sets(P, A, CandidateConf(top_k=1)), candidate_sets(P, A, CandidateConf(top_k=4))
    assert sum(map(len, small)) < sum(map(len, large))  # K matters
    assert candidate_sets(P, A, CandidateConf(top1_only=True)) == [[s] for s in P.argmax(1).tolist()]


def test_anchor_follows_the_segment_not_a_stray_top1():
    # query 0..4 progress along reference 2,3,4,5,6, but frame 2's top-1 strays to 6 (still within δ = 2
    # of the progression, so the segment holds); the anchor is the best reference within 1 of the
    # segment's line at t = 2 (reference 4), which is 4 itself
    P = torch.full((5, 10), 0.01)
    for t, s in enumerate([2, 3, 6, 5, 6]):
        P[t, s] = 0.5
    P[2, 4] = 0.3
    P = P / P.sum(1, keepdim=True)
    conf = CandidateConf(delta=2, min_length=2, max_length=5, top_k=1)
    assert matched_segments(P.argmax(1).tolist(), [1.0] * 5, conf) == [(0, 4)]
    sets = candidate_sets(P, torch.log(P), conf)
    assert sets[2] == [4, 6]  # the anchor, then the global top-1
    assert [s[0] for s in sets] == [2, 3, 4, 5, 6]
    exact = candidate_sets(P, torch.log(P), CandidateConf(delta=0, min_length=1, max_length=5, top_k=1))
    assert [s[0] for s in exact] == [2, 3, 6, 5, 6]  # δ = 0 breaks the segment: anchors are the top-1


def test_soft_argmax_recovers_a_shift_and_warps_the_reference_onto_the_query():
    g = torch.Generator().manual_seed(0)
    fr = torch.randn(2, 64, 12, 12, generator=g) * 3
    fq = torch.roll(fr, shifts=(-1, -2), dims=(2, 3))  # fq(x, y) = fr(x + 2, y + 1)
    P = local_correlation(fq, fr, k=5)
    assert torch.allclose(P.sum(1), torch.ones(2, 12, 12), atol=1e-5)
    disp = expected_displacement(P, k=5)
    warped = warp(fr, disp)
    inner = (slice(None), slice(None), slice(2, 9), slice(2, 9))
    assert torch.allclose(disp[:, 0][inner[0], inner[2], inner[3]], torch.full((2, 7, 7), 2.0), atol=1e-3)
    assert torch.allclose(disp[:, 1][inner[0], inner[2], inner[3]], torch.full((2, 7, 7), 1.0), atol=1e-3)
    assert torch.allclose(warped[inner], fq[inner], atol=1e-3)
    assert P[:, :, 0, 0].argmax(1).tolist() == [12 + 2 + 5, 12 + 2 + 5]  # offsets off the grid are excluded
    assert float(P[:, 0, 0, 0].max()) == 0.0


def test_patch_confidence_peaky_versus_uniform():
    k2 = 25
    onehot = torch.zeros(1, k2, 2, 2)
    onehot[:, 3] = 1
    uniform = torch.full((1, k2, 2, 2), 1 / k2)
    assert torch.allclose(patch_confidence(onehot, 1.0, 1.0), torch.full((1, 1, 2, 2), 2.0), atol=1e-5)
    assert torch.allclose(patch_confidence(uniform, 1.0, 1.0), torch.full((1, 1, 2, 2), 1 / k2), atol=1e-5)
    assert torch.allclose(patch_confidence(uniform, 0.0, 1.0), torch.zeros(1, 1, 2, 2), atol=1e-5)


def test_fusion_is_the_confidence_weighted_mean_per_query_frame():
    feats = torch.tensor([1.0, 3.0, 10.0]).view(3, 1, 1, 1)
    weight = torch.tensor([1.0, 3.0, 0.5]).view(3, 1, 1, 1)
    fused = fuse(feats, weight, torch.tensor([0, 0, 1]), 2, 1e-6)
    assert torch.allclose(fused.flatten(), torch.tensor([(1 + 9) / 4, 10.0]), atol=1e-5)


@pytest.fixture(scope="module")
def tiny_net():
    torch.manual_seed(0)
    return VSCDNet(SmallConvEncoder(embed_dim=32, widths=(8, 16, 32), input_size=64), HeadConf(coarse_levels=1))


def test_forward_shapes_and_gradients_reach_every_module(tiny_net):
    ref, query = torch.randn(5, 3, 64, 64), torch.randn(3, 3, 64, 64)
    tiny_net.train()
    out = tiny_net(ref, query)
    assert out.logits.shape == (3, 1, 64, 64) and out.matching.shape == (3, 5)
    assert torch.allclose(out.matching.sum(1), torch.ones(3))
    (out.logits.mean() + out.matching[:, 0].sum()).backward()
    for name in ("encoder.stem.0.0.weight", "alignment.token.token", "alignment.refine.2.weight",
                 "change_head.reduce.weight", "decoder.out.weight", "decoder.rgb.3.0.weight"):
        grad = dict(tiny_net.named_parameters())[name].grad
        assert grad is not None and grad.abs().sum() > 0, name
    tiny_net.zero_grad()


def test_bfloat16_autocast_keeps_everything_finite(tiny_net):
    tiny_net.eval()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = tiny_net(torch.randn(4, 3, 64, 64) * 50, torch.randn(2, 3, 64, 64) * 50)
    assert torch.isfinite(out.logits.float()).all() and torch.isfinite(out.matching).all()


def test_ablation_switches_set_the_fusion_weights_and_candidates(tiny_net, monkeypatch):
    import vscd_model.modeling.vscdnet as vscdnet

    seen = {}

    def recording_fuse(features, weight, query_index, n, eps):
        seen["weight"], seen["index"] = weight.clone(), query_index.clone()
        return fuse(features, weight, query_index, n, eps)

    monkeypatch.setattr(vscdnet, "fuse", recording_fuse)
    net = copy.deepcopy(tiny_net).eval()
    ref, query = torch.randn(6, 3, 64, 64), torch.randn(3, 3, 64, 64)
    runs = {}
    with torch.no_grad():
        for name, sw in {"full": Switches(), "top1": Switches(top1_only=True),
                         "no_cf": Switches(frame_confidence=False),
                         "no_csp": Switches(patch_confidence=False),
                         "no_token": Switches(alignment_token=False)}.items():
            net.switches = sw
            out = net(ref, query)
            runs[name] = (out, seen["weight"], seen["index"])
    full, w_full, qi = runs["full"]
    si = torch.tensor([s for c in full.candidates for s in c])
    cf = full.matching[qi, si].view(-1, 1, 1, 1)
    _, w_no_cf, _ = runs["no_cf"]
    _, w_no_csp, _ = runs["no_csp"]
    assert torch.allclose(w_no_csp, cf.expand_as(w_no_csp))          # C_f only
    assert torch.allclose(w_full, w_no_cf * cf, rtol=1e-5)            # C_f · C_sp
    assert not torch.allclose(w_no_cf, w_no_cf.mean())                # C_sp varies over the grid
    assert all(len(c) == 1 for c in runs["top1"][0].candidates) and any(len(c) > 1 for c in full.candidates)
    assert not torch.allclose(runs["no_token"][0].matching, full.matching)


def test_sam_vit_b_loads_from_the_official_checkpoint_layout(tmp_path):
    from vscd_model.modeling.sam_encoder import SamViTEncoder, segment_anything_module

    torch.manual_seed(0)
    # random weights, the official full-model key layout
    sam = segment_anything_module("build_sam").build_sam_vit_b(None)
    ckpt = tmp_path / "sam_vit_b_01ec64.pth"
    torch.save(sam.state_dict(), ckpt)
    enc = SamViTEncoder.from_checkpoint(ckpt, input_size=1024)
    assert enc.frozen and not any(p.requires_grad for p in enc.parameters())
    for k, v in sam.image_encoder.state_dict().items():
        assert torch.equal(enc.vit.state_dict()[k], v), k
    x = torch.randn(1, 3, 1024, 1024)
    tokens = enc(x)
    assert tokens.shape == (1, 768, 64, 64)
    with torch.no_grad():  # the official forward is neck(our tokens)
        assert torch.allclose(sam.image_encoder.neck(tokens), sam.image_encoder(x), atol=1e-4)
        small = enc.__class__(enc.vit, input_size=256)(torch.randn(1, 3, 256, 256))
    assert small.shape == (1, 768, 16, 16)
    state = sam.state_dict()
    del state["image_encoder.blocks.3.attn.qkv.weight"]
    torch.save(state, tmp_path / "broken.pth")
    with pytest.raises(InputError, match="not a SAM ViT-B checkpoint"):
        SamViTEncoder.from_checkpoint(tmp_path / "broken.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="not a readable PyTorch checkpoint"):
        SamViTEncoder.from_checkpoint(tmp_path / "junk.pth")


def test_coarse_to_fine_reaches_beyond_the_window():
    from vscd_model.modeling.correspondence import coarse_displacement

    g = torch.Generator().manual_seed(1)
    base = torch.nn.functional.interpolate(torch.randn(1, 64, 8, 8, generator=g), size=(32, 32), mode="bilinear",
                                           align_corners=False) * 6  # smooth features: matchable when pooled
    fr = base
    fq = torch.roll(fr, shifts=(0, -5), dims=(2, 3))  # fq(x) = fr(x + 5): beyond a 5x5 window (reach 2)
    single = expected_displacement(local_correlation(fq, fr, 5), 5)
    start = coarse_displacement(fq, fr, 5, 1, 1.0)
    total = start + expected_displacement(local_correlation(fq, warp(fr, start), 5), 5)
    inner = (0, 0, slice(8, 24), slice(6, 20))
    assert float(single[inner].mean()) <= 2.0 + 1e-4
    assert abs(float(total[inner].median()) - 5.0) < 0.5


def test_pixel_residual_cancels_a_shift_and_a_lighting_change_but_not_a_new_object():
    from vscd_model.modeling.correspondence import pixel_residual, to_pixels

    g = torch.Generator().manual_seed(2)
    smooth = torch.nn.functional.interpolate(torch.randn(1, 3, 8, 8, generator=g), size=(64, 64), mode="bilinear",
                                             align_corners=False)
    ref = smooth
    query = torch.roll(smooth, shifts=-8, dims=3) * 1.7 + 0.4  # q(x) = r(x + 8 px): one token at stride 8
    query[:, :, 20:30, 10:20] = 3.0                              # an object only the query has
    stride, h = 8, 8
    shift = torch.zeros(1, 2, h, h)
    shift[:, 0] = 1.0                                            # the right flow: +1 token in x
    weight = torch.ones(1, 1, h, h)
    index = torch.tensor([0])
    right = pixel_residual(query, ref, to_pixels(shift, (64, 64), stride), weight, index, index, 1e-6)
    wrong = pixel_residual(query, ref, torch.zeros(1, 2, 64, 64), weight, index, index, 1e-6)
    assert right.shape == (1, 4, 64, 64)
    background = torch.ones(64, 64, dtype=torch.bool)
    background[18:32, 8:22] = False
    background[:, 52:] = False                                   # where the warp leaves the reference
    res, share = right[0, :3].mean(0), right[0, 3]
    assert float(res[background].mean()) < 0.25 * float(wrong[0, :3].mean(0)[background].mean())
    assert float(res[21:29, 11:19].mean()) > 4 * float(res[background].mean())
    assert float(share[:, :50].min()) > 0.99 and float(share[:, 60:].max()) < 0.01


def test_with_pixel_residual_the_decoder_sees_the_reference_pixels():
    torch.manual_seed(0)
    net = VSCDNet(SmallConvEncoder(embed_dim=32, widths=(8, 16, 32), input_size=64),
                  HeadConf(pixel_residual=True, decoder_widths=(32, 16, 8))).eval()
    ref, query = torch.randn(4, 3, 64, 64), torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        tokens_ref, tokens_query = net.encode(ref), net.encode(query)
        a = net.forward_tokens(tokens_ref, tokens_query, query, ref).logits
        b = net.forward_tokens(tokens_ref, tokens_query, query, ref.flip(3)).logits  # same tokens, other pixels
    assert a.shape == (2, 1, 64, 64) and not torch.allclose(a, b)
    assert [b[0].out_channels for b in net.decoder.blocks] == [32, 16, 8]
    assert all(rgb[0].in_channels == 3 + 4 for rgb in net.decoder.rgb.values())  # RGB, residual, covered share


def test_the_learned_matching_projection_moves_the_patch_flow():
    torch.manual_seed(0)
    net = VSCDNet(SmallConvEncoder(embed_dim=32, widths=(8, 16, 32), input_size=64),
                  HeadConf(coarse_levels=1, match_channels=8)).train()
    out = net(torch.randn(4, 3, 64, 64), torch.randn(2, 3, 64, 64))
    assert out.displacement.shape == (sum(map(len, out.candidates)), 2, 8, 8)
    out.displacement.abs().sum().backward()
    for name in ("match_proj.0.weight", "match_proj.2.weight"):
        grad = dict(net.named_parameters())[name].grad
        assert grad is not None and grad.abs().sum() > 0, name


def test_decoder_widths_must_match_the_token_stride():
    from vscd_model.modeling.decoder import QueryGuidedDecoder

    assert len(QueryGuidedDecoder(64, 16).blocks) == 4
    with pytest.raises(ValueError, match="one width per"):
        QueryGuidedDecoder(64, 16, widths=(64, 32, 16))


def test_the_frozen_backbone_is_cut_from_the_segmenter_by_output_name(tmp_path):
    """VSCDNet's encoder is the segmenter's named ``semantic_tokens`` output (not a traced node
    name): an exported segmenter cut by make_resizable gives its first 128 embedding channels at
    any input size, and the bundled segmenter carries that output."""
    import numpy as np
    import onnxruntime as ort

    from annotator.segment.export import SEMANTIC_OUTPUT, export
    from annotator.segment.modeling.segmenter import PromptableSegmenter
    from annotator.segment.onnx_models import BUNDLED_DIR
    from vscd_model.modeling.segmenter_encoder import make_resizable

    torch.manual_seed(0)
    model = PromptableSegmenter().eval()
    enc, _ = export(model, tmp_path)
    make_resizable(enc, tmp_path / "backbone.onnx")
    session = ort.InferenceSession(str(tmp_path / "backbone.onnx"))
    for size in (128, 192):
        x = torch.randn(2, 3, size, size)
        (tokens,) = session.run(None, {session.get_inputs()[0].name: x.numpy()})
        with torch.no_grad():
            expected = model.image_encoder(x)[:, :128].numpy()
        np.testing.assert_allclose(tokens, expected, atol=1e-4)
    bundled = ort.InferenceSession(str(BUNDLED_DIR / "encoder.onnx"))
    assert SEMANTIC_OUTPUT in [o.name for o in bundled.get_outputs()]
