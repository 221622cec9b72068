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
    p.model.box_windows = False  # the whole 64² grid, as the graph is fed here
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


def _smoke_model(seed: int = 0):
    """A smoke-sized segmenter with random weights and BatchNorm statistics (so that folding them matters)."""
    import torch

    from annotator.segment.modeling.segmenter import Architecture, PromptableSegmenter

    torch.manual_seed(seed)
    model = PromptableSegmenter(Architecture(**train.confs["smoke"]["arch"]))
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0, 0.2)
    return model.eval()


def _outputs(model, image, prompt):
    import torch

    with torch.no_grad():
        emb = model.image_encoder(image)
        return (emb, *model.decode(emb, *prompt))


def test_an_exported_model_imports_back_into_the_same_function(tmp_path):
    """``import_onnx`` inverts ``export`` although the exporter folds every BatchNorm into its convolution:
    embedding, low-res logits and predicted IoU of the imported model are the original's."""
    import torch

    from annotator.segment.export import export, import_onnx
    from annotator.segment.modeling.segmenter import Architecture

    model = _smoke_model()
    export(model, tmp_path)
    back = import_onnx(tmp_path, Architecture(**train.confs["smoke"]["arch"]))
    image = torch.randn(2, 3, 128, 128)
    prompt = (torch.tensor([[[30.0, 20.0], [90.0, 100.0]]] * 2), torch.tensor([[2.0, 3.0], [1.0, -1.0]]),
              torch.randn(2, 1, 32, 32), torch.tensor([0.0, 1.0]))
    for a, b in zip(_outputs(model, image, prompt), _outputs(back, image, prompt)):
        assert torch.allclose(a, b, atol=1e-4), float((a - b).abs().max())
    other = _outputs(_smoke_model(seed=1), image, prompt)  # the comparison can tell two models apart
    assert not torch.allclose(other[1], _outputs(back, image, prompt)[1], atol=1e-2)


def test_the_outside_loss_is_the_mask_share_beyond_the_box_and_its_margin():
    import torch

    logits = torch.full((3, 4, 40, 40), -20.0)
    logits[:, 0, 10:20, 10:20] = 20.0  # 100 cells inside the box
    logits[1, 0, 30:35, 30:35] = 20.0  # 25 far outside it
    points = torch.tensor([[[20.0, 20.0], [40.0, 40.0]]] * 3)  # crop pixels, two per cell: cells 10..19
    boxed = torch.tensor([[2.0, 3.0]] * 2 + [[1.0, -1.0]])  # the third prompt is a click: not counted
    share = train._outside_share(logits, points, boxed, stride=2.0)
    assert abs(share.item() - (0.0 + 25 / 126) / 2) < 1e-3
    assert train._outside_share(logits, points, torch.tensor([[1.0, -1.0]] * 3), stride=2.0).item() == 0.0


def test_fine_tuning_trains_the_decoder_and_keeps_the_encoder_bit_for_bit(tmp_path):
    from annotator.segment.export import import_onnx
    from annotator.segment.modeling.segmenter import Architecture

    base, tuned = tmp_path / "base", tmp_path / "tuned"
    train.main(train.confs["smoke"], base, tmp_path / "cache", progress=False)
    assert cli(["-q", "train", "segmenter", "--conf", "smoke-tight", "--init", str(base), "--out", str(tuned),
                "--cache", str(tmp_path / "cache")]) == 0
    info = json.loads((tuned / "model.json").read_text())
    assert (tuned / "encoder.onnx").read_bytes() == (base / "encoder.onnx").read_bytes()
    assert (tuned / "decoder.onnx").read_bytes() != (base / "decoder.onnx").read_bytes()
    assert info["init"]["conf"] == train.confs["smoke"] and "val_outside" in info["history"][0]
    arch = Architecture(**train.confs["smoke"]["arch"])
    a, b = import_onnx(base, arch).state_dict(), import_onnx(tuned, arch).state_dict()
    assert all((a[k] == b[k]).all() for k in a if k.startswith("image_encoder."))
    assert any(not (a[k] == b[k]).all() for k in a if k.startswith("mask_decoder."))
    assert Predictor(str(tuned)).model.clicks_single_mask  # still a model trained here


def test_a_fine_tuning_conf_needs_its_starting_model_and_only_it_takes_one(tmp_path, capsys):
    code = cli(["-q", "train", "segmenter", "--conf", "bundled-tight", "--out", str(tmp_path / "a")])
    assert code == 2 and "--init" in capsys.readouterr().err
    code = cli(["-q", "train", "segmenter", "--init", str(BUNDLED_DIR), "--out", str(tmp_path / "b")])
    assert code == 2 and "from scratch" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    code = cli(["-q", "train", "segmenter", "--conf", "bundled-tight", "--init", str(tmp_path / "empty"),
                "--out", str(tmp_path / "c")])
    assert code == 2 and "encoder.onnx" in capsys.readouterr().err
    assert not any((tmp_path / n).exists() for n in "abc")


def test_the_shipped_model_imports_back_into_what_its_graphs_compute():
    """The graphs onnxruntime runs and the imported torch model agree (embedding, logits, IoU): a fine-tune
    starts from exactly the shipped model."""
    import onnxruntime as ort
    import torch

    from annotator.segment.export import SamDecoderContract, SamEncoderContract, import_onnx

    model = import_onnx(BUNDLED_DIR)
    images = np.random.default_rng(0).normal(size=(1, 3, 1024, 1024)).astype(np.float32)
    (emb,) = ort.InferenceSession(str(BUNDLED_DIR / "encoder.onnx")).run(["image_embeddings"], {"images": images})
    feeds = {"image_embeddings": emb, "point_coords": np.array([[[300, 200], [700, 600]]], np.float32),
             "point_labels": np.array([[2, 3]], np.float32), "mask_input": np.zeros((1, 1, 256, 256), np.float32),
             "has_mask_input": np.zeros(1, np.float32), "orig_im_size": np.array([480, 640], np.float32)}
    _, iou, low = ort.InferenceSession(str(BUNDLED_DIR / "decoder.onnx")).run(None, feeds)
    with torch.no_grad():
        mine = SamEncoderContract(model)(torch.from_numpy(images))[0].numpy()
        _, my_iou, my_low = SamDecoderContract(model)(*(torch.from_numpy(v) for v in feeds.values()))
    assert np.abs(mine - emb).max() < 1e-3 and np.abs(my_low.numpy() - low).max() < 1e-3
    assert np.abs(my_iou.numpy() - iou).max() < 1e-4


def test_a_box_is_decoded_on_its_window_with_the_masks_of_the_whole_grid():
    """The bundled decoder takes any embedding size, so a box prompt is decoded on the box and a margin of cells
    around it (``BOX_WINDOW_MARGIN``): inside the box (+5 %, what the predictor keeps) the mask is the whole grid's;
    beyond the window the low-res logits are background, and they feed back as a mask prompt."""
    from pathlib import Path

    from annotator.io.recording import open_recording
    from annotator.metrics import iou
    from annotator.segment import prompt_region

    p = Predictor("bundled", restrict=False)
    assert p.model.box_windows
    example = Path(__file__).parent.parent / "examples" / "pair_0000" / "query.mp4"
    (_, image), = open_recording(example).frames([20])
    p.set_image(np.ascontiguousarray(image))
    for box in ([40, 30, 120, 110], [150, 60, 250, 200], [5, 150, 90, 235]):
        box = np.array(box, np.float32)
        p.model.box_windows = False
        whole = p.predict(box=box, multimask_output=False)
        p.model.box_windows = True
        windowed = p.predict(box=box, multimask_output=False)
        coords = p.model.transform.apply_coords(box.reshape(2, 2), image.shape[:2])
        r0, r1, c0, c1 = p.model._window(coords, (64, 64))
        assert (r1 - r0) * (c1 - c0) < 0.8 * 64 * 64  # a window, not the grid
        agree = iou(prompt_region.restrict(windowed.masks[0], box), prompt_region.restrict(whole.masks[0], box))
        assert agree > 0.995, (box, agree)  # the window holds the decoder's receptive field
        outside = np.ones((256, 256), bool)
        outside[4 * r0:4 * r1, 4 * c0:4 * c1] = False
        assert (windowed.low_res[0][outside] < 0).all() and outside.any()
        # fed back as a mask prompt, the windowed logits (background beyond the window) act as the whole grid's
        again = p.predict(box=box, mask_input=windowed.low_res[0], multimask_output=False)
        like_whole = p.predict(box=box, mask_input=whole.low_res[0], multimask_output=False)
        assert iou(prompt_region.restrict(again.masks[0], box), prompt_region.restrict(like_whole.masks[0], box)) > 0.9
