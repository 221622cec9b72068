"""Masks cut to what the prompt allows, the leak figure, the distractor reproduction, the
training's corrective clicks and the worker threads."""

import itertools
import threading

import numpy as np
import pytest

from annotator.eval.segmenter import with_distractor
from annotator.segment import data, prompt_region
from annotator.segment.onnx_models import Embedding, OnnxSegmenter, Prediction
from annotator.segment.predictor import Predictor
from annotator.threads import thread_map


def _two_regions() -> np.ndarray:
    mask = np.zeros((100, 200), bool)
    mask[20:50, 20:60] = True  # the object
    mask[60:90, 150:190] = True  # a second region far away
    return mask


def test_a_box_prompt_keeps_only_its_box_and_margin():
    mask = _two_regions()
    mask[20:50, 60:62] = True  # 2 px over the box's right edge: inside the 5 % margin (2 px of 40)
    out = prompt_region.restrict(mask, box=[20, 20, 59, 49])
    assert out[20:50, 20:62].all() and not out[60:90, 150:190].any()
    assert prompt_region.outside_box_share(mask, [20, 20, 59, 49]) == pytest.approx(1200 / (1200 + 1200 + 60))
    assert prompt_region.outside_box_share(out, [20, 20, 59, 49]) == 0.0


def test_clicks_keep_the_regions_holding_a_positive_click():
    mask = _two_regions()
    kept = prompt_region.restrict(mask, points=[[30, 30], [170, 70]], labels=[1, 0])
    assert kept[20:50, 20:60].all() and not kept[60:90, 150:190].any()
    both = prompt_region.restrict(mask, points=[[30, 30], [170, 70]], labels=[1, 1])
    assert np.array_equal(both, mask)
    near = prompt_region.restrict(mask, points=[[140, 75]], labels=[1])  # just off the far region
    assert near[60:90, 150:190].all() and not near[20:50, 20:60].any()
    assert np.array_equal(prompt_region.restrict(mask, points=[[30, 30]], labels=[0]), mask)  # negatives only


class _Leaky(OnnxSegmenter):
    """A stand-in model that always predicts the object plus a far region."""

    name = "leaky"

    def embed(self, image):
        return Embedding({}, image.shape[:2])

    def decode(self, embedding, prompts, multimask):
        k = 3 if multimask else 1
        return [Prediction(np.repeat(_two_regions()[None], k, 0), np.ones(k, np.float32),
                           np.zeros((k, 256, 256), np.float32)) for _ in prompts]


def test_the_predictor_restricts_unless_told_not_to():
    image = np.zeros((100, 200, 3), np.uint8)
    for restrict, far in ((True, False), (False, True)):
        p = Predictor(_Leaky(), restrict=restrict)
        p.set_image(image)
        pred = p.predict(box=np.array([20, 20, 59, 49], np.float32), multimask_output=False)
        assert pred.masks[0][60:90, 150:190].any() == far and pred.masks[0][20:50, 20:60].all()


def test_the_distractor_is_a_far_copy_and_leaves_the_object():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 50, (120, 160, 3), dtype=np.uint8)
    mask = np.zeros((120, 160), bool)
    mask[10:30, 15:40] = True
    image[mask] = (200, 30, 30)
    out = with_distractor(image, mask)
    assert np.array_equal(out[mask], image[mask])
    red = np.all(out == (200, 30, 30), axis=2) & ~mask
    ys, xs = np.nonzero(red)
    assert red.sum() == mask.sum() and ys.min() >= 60 and xs.min() >= 100  # the far corner, whole


def test_training_corrective_clicks_fall_on_the_error_with_its_sign():
    gt = np.zeros((60, 60), bool)
    gt[10:50, 10:50] = True
    pred = gt.copy()
    pred[10:50, 40:50] = False  # a missed band
    pred[0:5, :] = True  # a false band
    rng = np.random.default_rng(0)
    for _ in range(50):
        (x, y), label = data.sampled_corrective_click(rng, pred, gt)
        assert pred[int(y), int(x)] != gt[int(y), int(x)] and label == int(gt[int(y), int(x)])
    assert data.sampled_corrective_click(rng, gt, gt) is None


def test_thread_map_keeps_order_reads_ahead_little_and_raises():
    read = []

    def items():
        for i in range(100):
            read.append(i)
            yield i

    seen = []
    for out in thread_map(lambda i: (i, threading.get_ident()), items(), workers=2):
        seen.append(out[0])
        assert len(read) <= len(seen) + 4  # at most two items per worker in flight
    assert seen == list(range(100))
    assert list(thread_map(lambda i: i * 2, range(5), workers=1)) == [0, 2, 4, 6, 8]

    def boom(i):
        if i == 3:
            raise ValueError("frame 3")
        return i

    with pytest.raises(ValueError, match="frame 3"):
        list(itertools.islice(thread_map(boom, range(10), workers=2), 10))


def test_raw_masks_are_a_different_run():
    """``annotate pair --unrestricted-masks`` must not reuse a restricted run's finished outputs or object caches."""
    from pathlib import Path

    from annotator.label import propagate
    from pipelines.pair import pipeline

    example = Path(__file__).parent.parent / "examples" / "pair_0000"
    inputs = pipeline.Inputs(example / "query.mp4", example / "auxiliary.mp4", example / "reference.mp4")
    raw = pipeline.Inputs(example / "query.mp4", example / "auxiliary.mp4", example / "reference.mp4",
                          restrict_masks=False)
    assert inputs.key() != raw.key()
    assert propagate.confs["default"]["restrict_masks"] is True  # part of every object's cache key (its conf)
