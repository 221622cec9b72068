"""The segmenter learns from real photos (COCO polygons, DAVIS masks), and propagation cannot run away."""

import json
from dataclasses import dataclass

import cv2
import numpy as np
import pytest

from annotator.cli import main as cli
from annotator.errors import InputError
from annotator.io import real_photos
from annotator.segment import real_data, train
from annotator.segment.predictor import Predictor
from real_layouts import make_real_train, texture


def test_coco_polygons_become_instances_the_smaller_in_front(tmp_path):
    root = make_real_train(tmp_path / "real", images=29)
    frame = real_data.coco_frame(root / "coco128_seg", real_photos.coco_images(root / "coco128_seg")[0])
    small, big = frame.instance == 1, frame.instance == 2
    assert small[20:30, 30:40].all() and small.sum() <= 11 * 11  # drawn last: in front of the big one
    assert big[10:51, 20:61].sum() == 41 * 41 - small.sum() and not big[:10].any()


def test_a_fixed_part_of_each_source_is_held_out(tmp_path):
    root = make_real_train(tmp_path / "real", images=30, frames=6)
    train_frames = real_data.real_frames(root, "train", davis_every=2)
    held = real_data.real_frames(root, "held-out", davis_every=2)
    assert len(held) == real_photos.COCO_HELD_OUT + 2 * 3  # the last 28 photos, the two named videos
    assert len(train_frames) == 30 - real_photos.COCO_HELD_OUT + 3
    with pytest.raises(InputError, match="coco128_seg"):
        real_data.real_frames(tmp_path / "nothing", "train")


def test_the_real_conf_fine_tunes_the_whole_model_on_real_photos(tmp_path, capsys):
    from annotator.segment.export import import_onnx
    from annotator.segment.modeling.segmenter import Architecture

    real = make_real_train(tmp_path / "real")
    base, tuned = tmp_path / "base", tmp_path / "tuned"
    train.main(train.confs["smoke"], base, tmp_path / "cache", progress=False)
    code = cli(["-q", "train", "segmenter", "--conf", "smoke-real", "--init", str(base), "--out", str(tmp_path / "x"),
                "--cache", str(tmp_path / "cache")])
    assert code == 2 and "--real" in capsys.readouterr().err and not (tmp_path / "x").exists()
    code = cli(["-q", "train", "segmenter", "--conf", "smoke", "--real", str(real), "--out", str(tmp_path / "y")])
    assert code == 2 and "generated frames only" in capsys.readouterr().err and not (tmp_path / "y").exists()
    assert cli(["-q", "train", "segmenter", "--conf", "smoke-real", "--init", str(base), "--real", str(real),
                "--out", str(tuned), "--cache", str(tmp_path / "cache")]) == 0
    info = json.loads((tuned / "model.json").read_text())
    assert info["real_train_frames"] == 2 + 1 and info["real_held_out_frames"] == 28 + 2
    assert {"val_iou_generated", "val_iou_real"} <= set(info["history"][0])
    arch = Architecture(**train.confs["smoke"]["arch"])
    a, b = import_onnx(base, arch).state_dict(), import_onnx(tuned, arch).state_dict()
    assert any(not (a[k] == b[k]).all() for k in a if k.startswith("image_encoder."))
    assert any(not (a[k] == b[k]).all() for k in a if k.startswith("mask_decoder."))


@dataclass
class _Prediction:
    masks: np.ndarray
    scores: np.ndarray
    best: int = 0


class GrowingSegmenter:
    """A segmenter that answers a box with an ellipse in the box grown by 6 % per side: no single step is a jump,
    yet a track carried by its own masks' boxes grows without end."""

    clicks_single_mask = True

    def __init__(self):
        self.size = None

    def set_image(self, image):
        self.size = image.shape[:2]

    @property
    def embedding(self):
        return self.size

    def set_embedding(self, embedding):
        self.size = embedding

    def multimask_for(self, box=None):
        return False

    best_mask = Predictor.best_mask  # the predictor's own choice of mask, over this predict

    def predict(self, point_coords=None, point_labels=None, box=None, multimask_output=False):
        x0, y0, x1, y1 = box
        dx, dy = 0.06 * (x1 - x0), 0.06 * (y1 - y0)
        mask = np.zeros(self.size, np.uint8)
        cv2.ellipse(mask, (int((x0 + x1) / 2), int((y0 + y1) / 2)), (int((x1 - x0) / 2 + dx), int((y1 - y0) / 2 + dy)),
                    0, 0, 360, 1, -1)
        return _Prediction(mask[None].astype(bool), np.array([0.9]))


def test_a_track_cannot_grow_into_its_surroundings(tmp_path):
    from annotator import ingest
    from annotator.label import propagate
    from annotator.label.prompts import FramePrompt, ObjectPrompt
    from annotator.matching import features

    rng = np.random.default_rng(3)
    still = texture(rng, 240, 320)
    (tmp_path / "video").mkdir()
    for f in range(16):
        cv2.imwrite(str(tmp_path / "video" / f"{f:03d}.png"), still)
    frames = ingest.main({"stride": 1, "max_side": 320}, tmp_path / "video", tmp_path / "work", progress=False)
    feats = features.main(features.confs["rootsift"], frames, tmp_path / "work", progress=False)
    conf = dict(propagate.confs["default"], refine_masks=False)
    obj = ObjectPrompt(1, "appeared", "query", (FramePrompt(0, (140.0, 100.0, 180.0, 130.0)),))
    (track,) = propagate.propagate(conf, GrowingSegmenter(), frames, feats, [obj], progress=False)
    first = track.masks[0].sum()
    assert max(m.sum() for m in track.masks.values()) <= conf["max_growth"] * first
    free = dict(conf, max_growth=1e9)  # the guard off: the same segmenter's track runs away
    (loose,) = propagate.propagate(free, GrowingSegmenter(), frames, feats, [obj], progress=False)
    assert max(m.sum() for m in loose.masks.values()) > 4 * first


def test_eval_propagation_measures_j_on_a_davis_layout_video(tmp_path, capsys):
    """``annotate eval propagation``: one box from the first mask, the tool's propagation, J per video (first frame
    left out), overlays."""
    rng = np.random.default_rng(5)
    root = tmp_path / "davis"
    background = (0.4 * texture(rng, 240, 320, 6) + 70).astype(np.uint8)  # muted: a thing of its own colour on it
    thing = (0.3 * texture(rng, 60, 70, 3) + np.array([170, 90, 20])).astype(np.uint8)
    for f in range(10):
        img, mask = background.copy(), np.zeros((240, 320), np.uint8)
        x, y = 60 + 12 * f, 80 + 3 * f
        img[y:y + 60, x:x + 70] = thing
        mask[y:y + 60, x:x + 70] = 255
        for sub, im, ext in (("JPEGImages", img, "jpg"), ("Annotations", mask, "png")):
            (root / sub / "square").mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / sub / "square" / f"{f:05d}.{ext}"), im)
    code = cli(["-q", "eval", "propagation", "--davis", str(root), "--json", "--overlays", str(tmp_path / "ov"),
                "--cache", str(tmp_path / "cache")])
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    (row,) = result["videos"]
    assert code == 0 and row["video"] == "square" and len(row["J_per_frame"]) == 10
    assert row["J"] == pytest.approx(np.mean(row["J_per_frame"][1:]), abs=2e-3) and row["J"] > 0.7
    assert (tmp_path / "ov" / "square" / "00000.png").is_file() and (tmp_path / "ov" / "square" / "00009.png").is_file()
    code = cli(["-q", "eval", "propagation", "--davis", str(root), "--videos", "nope", "--cache", str(tmp_path / "c")])
    assert code == 2 and "nope" in capsys.readouterr().err


class DifferenceSegmenter(GrowingSegmenter):
    """A segmenter that answers a box with what differs there from a known empty background: exact masks."""

    def __init__(self, background: np.ndarray):
        super().__init__()
        self.background, self.image = background, None

    def set_image(self, image):
        self.image = image

    @property
    def embedding(self):
        return self.image

    def set_embedding(self, embedding):
        self.image = embedding

    def predict(self, point_coords=None, point_labels=None, box=None, multimask_output=False):
        x0, y0, x1, y1 = (int(round(v)) for v in box)
        inside = np.zeros(self.image.shape[:2], bool)
        inside[max(y0, 0):y1, max(x0, 0):x1] = True
        mask = inside & (np.abs(self.image.astype(int) - self.background).sum(2) > 30)
        return _Prediction(mask[None], np.array([0.95]))


def test_an_object_hidden_for_a_while_is_picked_up_again_and_another_one_is_not(tmp_path):
    """Frames 0-5 a red thing, 6-9 a blue one in its place (an occluder: another object), then the red thing
    again: the track stops at the blue one, is never given its pixels, and takes the red thing up again."""
    from annotator import ingest
    from annotator.label import propagate
    from annotator.label.prompts import FramePrompt, ObjectPrompt
    from annotator.matching import features

    rng = np.random.default_rng(4)
    background = texture(rng, 240, 320)
    background[..., 0] = 0  # no red: the red thing stands out
    (tmp_path / "video").mkdir()
    for f in range(16):
        img = background.copy()
        img[100:140, 140:190] = (220, 30, 30) if f < 6 or f >= 10 else (30, 30, 220)
        img[100:140:4, 140:190] //= 2  # some texture of its own
        cv2.imwrite(str(tmp_path / "video" / f"{f:03d}.png"), img[..., ::-1])
    frames = ingest.main({"stride": 1, "max_side": 320}, tmp_path / "video", tmp_path / "work", progress=False)
    feats = features.main(features.confs["rootsift"], frames, tmp_path / "work", progress=False)
    conf = dict(propagate.confs["default"], refine_masks=False)
    obj = ObjectPrompt(1, "appeared", "query", (FramePrompt(0, (140.0, 100.0, 190.0, 140.0)),))
    (track,) = propagate.propagate(conf, DifferenceSegmenter(background), frames, feats, [obj], progress=False)
    assert set(range(6)) <= set(track.masks) and not set(range(6, 10)) & set(track.masks)
    assert set(range(11, 16)) <= set(track.masks) and any("picked up again" in s for s in track.stops)
    assert any("appearance changed" in s for s in track.stops)
    (held,) = propagate.propagate(dict(conf, max_lost_frames=0), DifferenceSegmenter(background), frames, feats,
                                  [obj], progress=False)
    assert not set(range(6, 16)) & set(held.masks)  # without the look-out the track ends at the occluder
