"""The bundled segmenter: trained by the project's own command, run through the SAM v1 adapter."""

import json

import numpy as np

from annotator.cli import main as cli
from annotator.eval import segmenter as evaluate
from annotator.segment import Predictor, data, train
from annotator.segment.onnx_models import BUNDLED_DIR, Sam1Onnx


def test_training_command_exports_a_sam_v1_contract_model(tmp_path):
    info = train.main(train.confs["smoke"], tmp_path / "model", tmp_path / "cache", progress=False)
    assert (tmp_path / "model" / "model.json").is_file() and info["train_frames"] > 0
    p = Predictor(str(tmp_path / "model"))
    assert isinstance(p.model, Sam1Onnx)  # the same adapter as a user's SAM / MobileSAM export
    p.set_image(np.zeros((120, 160, 3), np.uint8))
    pred = p.predict(box=[20, 20, 80, 90])
    assert pred.masks.shape == (3, 120, 160) and pred.low_res.shape == (3, 256, 256)


def test_the_architecture_sizes_keep_the_embedding_contract():
    """Any widths and block count give SAM v1's (B, 256, S/16, S/16) embedding; the stride-16 blocks
    are dilated 1, 2, 4, 8 in turn; the default sizes are the shipped model's."""
    import torch

    from annotator.segment.modeling.image_encoder import ImageEncoder, Residual
    from annotator.segment.modeling.segmenter import Architecture, PromptableSegmenter

    encoder = ImageEncoder((8, 16, 40), blocks=5).eval()
    with torch.no_grad():
        assert encoder(torch.zeros(1, 3, 64, 64)).shape == (1, 256, 4, 4)
    blocks = [m for m in encoder.down if isinstance(m, Residual)][1:]  # after the stride-8 block
    assert [b.body[1].dilation[0] for b in blocks] == [1, 2, 4, 8, 1]
    shipped = json.loads((BUNDLED_DIR / "model.json").read_text())
    assert sum(p.numel() for p in PromptableSegmenter(Architecture(**shipped["conf"].get("arch", {}))).parameters()) \
        == shipped["parameters"]


def test_bundled_model_is_shipped_small():
    files = [BUNDLED_DIR / n for n in ("encoder.onnx", "decoder.onnx", "model.json", "MODEL_CARD.md")]
    assert all(f.is_file() for f in files)
    assert sum(f.stat().st_size for f in files) <= 20 * 2**20


def test_bundled_model_segments_held_out_objects():
    """Held-out generated frames (seeds never used in training): a tight box and one click
    must reach the bar the issue sets (box IoU >= 0.85, one click >= 0.7)."""
    result = evaluate.evaluate_synthetic("bundled", seed=0, pairs=6, preset="default", per_recording=4, progress=False)
    assert result["objects"] >= 100
    assert result["box_iou"] >= 0.85
    assert result["click1_iou"] >= 0.7


def test_evaluating_on_training_seeds_is_refused(capsys):
    info = json.loads((BUNDLED_DIR / "model.json").read_text())
    code = cli(["-q", "eval", "segmenter", "--seed", str(info["train_seeds"][0]), "--pairs", "1"])
    assert code == 2 and "overlap" in capsys.readouterr().err


def test_corrective_click_targets_the_largest_error():
    gt = np.zeros((50, 50), bool)
    gt[10:40, 10:40] = True
    pred = gt.copy()
    pred[10:40, 25:40] = False  # missed the right half
    point, label = data.corrective_click(pred, gt)
    assert label == 1 and 25 <= point[0] < 40 and 10 <= point[1] < 40
    pred = gt.copy()
    pred[0:8, 0:50] = True  # a false band on top
    assert data.corrective_click(pred, gt)[1] == 0
    assert data.corrective_click(gt, gt) is None


def test_the_cut_decoder_gives_the_masks_of_the_whole_graph():
    """The adapter runs the decoder without the export's in-graph upsampling and upsamples the chosen
    logits itself: the masks must be those the whole graph returns."""
    from pathlib import Path

    import onnxruntime as ort

    from annotator.io.recording import open_recording

    p = Predictor("bundled", restrict=False)  # the model's own masks, as the whole graph gives them
    assert p.model.cut
    example = Path(__file__).parent.parent / "examples" / "pair_0000" / "query.mp4"
    (_, image), = open_recording(example).frames([20])
    p.set_image(np.ascontiguousarray(image))
    whole = ort.InferenceSession(str(BUNDLED_DIR / "decoder.onnx"), providers=["CPUExecutionProvider"])
    for box, multimask in (([40, 30, 200, 180], False), ([10, 100, 120, 230], True)):
        pred = p.predict(box=np.array(box, np.float32), multimask_output=multimask)
        coords = p.model.transform.apply_coords(np.array(box, np.float32).reshape(2, 2), image.shape[:2])
        masks, iou, _ = whole.run(None, {
            "image_embeddings": p.embedding[0].tensors["image_embeddings"], "point_coords": coords[None],
            "point_labels": np.array([[2, 3]], np.float32), "mask_input": np.zeros((1, 1, 256, 256), np.float32),
            "has_mask_input": np.zeros(1, np.float32), "orig_im_size": np.array(image.shape[:2], np.float32)})
        sel = slice(1, 4) if multimask else slice(0, 1)
        assert np.allclose(pred.scores, iou[0, sel], atol=1e-6)
        agree = (pred.masks == (masks[0, sel] > 0)).mean()
        assert agree > 0.999, agree
