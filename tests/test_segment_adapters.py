"""SAM v1 / SAM2 adapters against tiny ONNX graphs with the real tensor contracts."""

import json

import numpy as np
import pytest
import torch

import tiny_onnx
from annotator.errors import InputError
from annotator.segment import Predictor, Prompt, load_segmenter
from annotator.segment.transforms import IMAGENET_MEAN, IMAGENET_STD, SAM_MEAN, SAM_STD

H, W = 200, 300  # landscape: SAM v1 resizes to 1024 x 683 and pads 341 rows


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny_onnx")
    return {"sam1": tiny_onnx.sam1(root / "sam1"), "sam1_pre": tiny_onnx.sam1(root / "sam1_pre", preprocess=True),
            "sam1_single": tiny_onnx.sam1(root / "sam1_single", k=1), "sam2": tiny_onnx.sam2(root / "sam2")}


class Recorder:
    """Wraps an onnxruntime session and keeps the feeds of the last run."""

    def __init__(self, session):
        self.session, self.feeds = session, []

    def run(self, names, feeds):
        self.feeds.append({k: np.array(v) for k, v in feeds.items()})
        return self.session.run(names, feeds)

    def __getattr__(self, name):
        return getattr(self.session, name)


def _image():
    img = np.zeros((H, W, 3), np.uint8)
    img[:] = (200, 100, 50)
    return img


def _predictor(path):
    model = load_segmenter(path)
    model.decoder = Recorder(model.decoder)
    p = Predictor(model)
    p.set_image(_image())
    return p


def _centroid(mask):
    ys, xs = np.nonzero(mask)
    return xs.mean(), ys.mean()


def test_sam1_resize_normalise_and_pad(models):
    p = Predictor(str(models["sam1"]))
    p.set_image(_image())
    emb = p.embedding[0].tensors["image_embeddings"][0]
    assert emb.shape == (256, 64, 64)
    expected = (np.array([200, 100, 50]) - SAM_MEAN) / SAM_STD
    rows = int(H * 1024 / W + 0.5)  # 683 resized rows; 16-px cells: 42 full, 1 partial, rest padding
    np.testing.assert_allclose(emb[:3, : rows // 16, :], expected[:, None, None] * np.ones((1, rows // 16, 64)),
                               atol=1e-4)
    np.testing.assert_allclose(emb[:3, rows // 16 + 1:, :], 0, atol=1e-6)
    np.testing.assert_allclose(emb[:3, rows // 16, 0], expected * (rows % 16) / 16, atol=1e-3)


def test_sam1_preprocess_variant_gets_the_resized_unnormalised_image(models):
    p = Predictor(str(models["sam1_pre"]))
    p.set_image(_image())
    assert p.model.preprocess_in_graph
    np.testing.assert_allclose(p.embedding[0].tensors["image_embeddings"][0, 0, 0, 0], (200 + 100 + 50) / 3, rtol=1e-4)


def test_sam1_click_is_scaled_and_padded(models):
    p = _predictor(models["sam1"])
    pred = p.predict(point_coords=[[150, 50]], point_labels=[1])
    feeds = p.model.decoder.feeds[-1]
    sx, sy = 1024 / W, int(H * 1024 / W + 0.5) / H  # segment-anything: new/old size per axis
    np.testing.assert_allclose(feeds["point_coords"], [[[150 * sx, 50 * sy], [0, 0]]], rtol=1e-6)
    np.testing.assert_array_equal(feeds["point_labels"], [[1, -1]])  # the padding point
    assert p.model.cut and "orig_im_size" not in feeds  # the graph is cut before its upsampling
    assert feeds["has_mask_input"][0] == 0
    # masks come back at the original size (upsampled by the adapter as the export would), where the click was
    assert pred.masks.shape == (3, H, W)
    cx, cy = _centroid(pred.masks[0])
    assert abs(cx - 150) < 1 and abs(cy - 50) < 1


def test_sam1_box_is_two_points_labelled_2_and_3_without_padding(models):
    p = _predictor(models["sam1"])
    p.predict(point_coords=[[20, 30]], point_labels=[0], box=[100, 40, 200, 160])
    feeds = p.model.decoder.feeds[-1]
    scale = np.array([1024 / W, int(H * 1024 / W + 0.5) / H])
    np.testing.assert_allclose(feeds["point_coords"][0], np.array([[20, 30], [100, 40], [200, 160]]) * scale, rtol=1e-6)
    np.testing.assert_array_equal(feeds["point_labels"], [[0, 2, 3]])
    assert not p.model.box_windows and feeds["image_embeddings"].shape == (1, 256, 64, 64)  # SAM's fixed grid, whole


def test_sam1_multimask_selection_by_predicted_iou(models):
    p = _predictor(models["sam1"])
    multi = p.predict(point_coords=[[150, 50]], point_labels=[1])
    np.testing.assert_allclose(multi.scores, tiny_onnx.IOU[1:4])
    assert multi.best == 1  # 0.9 is the second of masks 1..3
    single = p.predict(point_coords=[[150, 50]], point_labels=[1], multimask_output=False)
    assert single.masks.shape == (1, H, W) and single.scores[0] == pytest.approx(tiny_onnx.IOU[0])
    only = _predictor(models["sam1_single"]).predict(point_coords=[[150, 50]], point_labels=[1])
    assert only.masks.shape[0] == 1  # a --return-single-mask export


def test_sam1_mask_input_feedback(models):
    p = _predictor(models["sam1"])
    first = p.predict(point_coords=[[150, 50]], point_labels=[1])
    again = p.predict(point_coords=[[150, 50]], point_labels=[1], mask_input=first.low_res[first.best])
    feeds = p.model.decoder.feeds[-1]
    assert feeds["has_mask_input"][0] == 1
    np.testing.assert_array_equal(feeds["mask_input"][0, 0], first.low_res[first.best])
    # the tiny decoder adds the fed-back mask to its blob
    np.testing.assert_allclose(again.low_res[0], 2 * first.low_res[0], rtol=1e-5, atol=1e-5)


def test_sam2_stretch_normalisation(models):
    p = Predictor(str(models["sam2"]))
    p.set_image(_image())
    emb = p.embedding[0].tensors["image_embed"][0]
    expected = (np.array([200, 100, 50]) / 255 - IMAGENET_MEAN) / IMAGENET_STD
    np.testing.assert_allclose(emb[:3], expected[:, None, None] * np.ones((1, 64, 64)), atol=1e-4)  # no padding
    assert p.embedding[0].tensors["high_res_feats_0"].shape == (1, 32, 256, 256)


def test_sam2_batch_of_prompts_coordinates_padding_and_selection(models):
    p = _predictor(models["sam2"])
    prompts = [Prompt(points=[[150, 50]], labels=[1]), Prompt(points=[[30, 150], [200, 20]], labels=[1, 0],
                                                              box=[10, 10, 90, 190])]
    multi = p.predict_batch(prompts)
    feeds = p.model.decoder.feeds[-1]
    assert feeds["point_coords"].shape == (2, 4, 2)
    sx, sy = 1024 / W, 1024 / H
    np.testing.assert_allclose(feeds["point_coords"][0, 0], [150 * sx, 50 * sy], rtol=1e-6)
    np.testing.assert_array_equal(feeds["point_labels"], [[1, -1, -1, -1], [1, 0, 2, 3]])
    np.testing.assert_allclose(feeds["point_coords"][1, 2:], [[10 * sx, 10 * sy], [90 * sx, 190 * sy]], rtol=1e-6)
    for pred, (x, y) in zip(multi, [(150, 50), (30, 150)]):
        assert pred.masks.shape == (3, H, W)
        cx, cy = _centroid(pred.masks[0])
        assert abs(cx - x) < 1 and abs(cy - y) < 1
    single = p.predict_batch(prompts, multimask_output=False)
    assert single[0].masks.shape == (1, H, W) and single[0].scores[0] == pytest.approx(0.9)


def test_sam2_mask_input_feedback(models):
    p = _predictor(models["sam2"])
    first = p.predict(point_coords=[[150, 50]], point_labels=[1])
    again = p.predict(point_coords=[[150, 50]], point_labels=[1], mask_input=first.low_res[first.best])
    assert p.model.decoder.feeds[-1]["has_mask_input"][0] == 1
    np.testing.assert_allclose(again.low_res[0], 2 * first.low_res[0], rtol=1e-5, atol=1e-5)


def test_model_path_resolution(models, tmp_path):
    folder = models["sam1"]
    assert load_segmenter(folder / "sam_decoder.onnx").name == "sam1"
    assert load_segmenter(folder / "sam_encoder.onnx").name == "sam1"
    lonely = tmp_path / "lonely"
    lonely.mkdir()
    (lonely / "sam_decoder.onnx").write_bytes((folder / "sam_decoder.onnx").read_bytes())
    with pytest.raises(InputError, match="sam_encoder.onnx is missing"):
        load_segmenter(lonely / "sam_decoder.onnx")
    with pytest.raises(InputError, match="no such model"):
        load_segmenter(tmp_path / "nope.onnx")
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "a_encoder.onnx").write_bytes(b"not onnx")
    (junk / "a_decoder.onnx").write_bytes(b"not onnx")
    with pytest.raises(InputError, match="not a loadable ONNX model"):
        load_segmenter(junk)


class WrongDecoder(torch.nn.Module):
    def forward(self, image_embeddings, point_coords, point_labels):
        return point_coords.sum() + image_embeddings.mean() + point_labels.sum()


def test_wrong_tensors_are_reported_with_expected_and_found(models, tmp_path):
    folder = tmp_path / "wrong"
    folder.mkdir()
    (folder / "x_encoder.onnx").write_bytes((models["sam1"] / "sam_encoder.onnx").read_bytes())
    tiny_onnx.export(WrongDecoder(), (torch.rand(1, 256, 64, 64), torch.rand(1, 2, 2), torch.rand(1, 2)),
                     folder / "x_decoder.onnx", ["image_embeddings", "point_coords", "point_labels"], ["scores"])
    with pytest.raises(InputError) as e:
        load_segmenter(folder)
    msg = str(e.value)
    assert "orig_im_size" in msg and "high_res_feats_0" in msg  # what was expected (both contracts)
    assert "found inputs ['image_embeddings', 'point_coords', 'point_labels']" in msg and "['scores']" in msg


def test_sam2_decoder_with_a_sam1_encoder_is_rejected(models, tmp_path):
    folder = tmp_path / "mixed"
    folder.mkdir()
    (folder / "m_encoder.onnx").write_bytes((models["sam1"] / "sam_encoder.onnx").read_bytes())
    (folder / "m_decoder.onnx").write_bytes((models["sam2"] / "sam2_decoder.onnx").read_bytes())
    with pytest.raises(InputError, match="SAM2 encoder takes 'image'"):
        load_segmenter(folder)


def test_clicks_get_the_single_mask_of_a_project_trained_model_only(models, tmp_path):
    """A SAM export answers clicks alone with its best multimask output (SAM's advice); a model made
    by ``annotate train segmenter`` (its model.json says so) with its single-mask output, which its
    training optimises for every prompt — in propagation as in the evaluation."""
    import shutil

    assert not load_segmenter(models["sam1"]).clicks_single_mask
    assert load_segmenter("bundled").clicks_single_mask
    ours = tmp_path / "ours"
    shutil.copytree(models["sam1"], ours)
    (ours / "model.json").write_text(json.dumps({"train_seeds": [1, 2], "best_val_iou_mask0": 0.7}))
    assert load_segmenter(ours).clicks_single_mask
    (ours / "model.json").write_text("{not json")
    assert not load_segmenter(ours).clicks_single_mask
    click = {"points": ((150.0, 50.0),), "labels": (1,)}
    assert _predictor(models["sam1"]).best_mask(**click)[1] == pytest.approx(0.9)  # the best of masks 1..3
    trained = _predictor(models["sam1"])
    trained.model.clicks_single_mask = True
    assert trained.best_mask(**click)[1] == pytest.approx(tiny_onnx.IOU[0])
