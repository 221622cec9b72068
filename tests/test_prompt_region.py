"""Masks cut to what the prompt allows, their boundaries refined, the leak figure, the distractor reproduction, the
training's corrective clicks and the worker threads."""

import itertools
import threading

import cv2
import numpy as np
import pytest

from annotator.eval.segmenter import with_distractor
from annotator.ingest import FrameSet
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
        p = Predictor(_Leaky(), restrict=restrict, refine=False)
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


def test_numpy_blas_runs_on_one_thread_in_a_labelling_job():
    """The job's parallelism is its own (frames on threads, onnxruntime's pools): BLAS threads would spin between
    products and take the cores from them."""
    from threadpoolctl import threadpool_info

    from annotator.threads import blas_on_one_thread

    np.ones((64, 64)) @ np.ones((64, 64))  # BLAS loaded
    seen = []

    @blas_on_one_thread()
    def job():
        seen.extend(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")

    job()
    assert seen and set(seen) == {1}


def test_raw_masks_are_a_different_run():
    """``annotate pair --unrestricted-masks`` (or ``--unrefined-masks``) must not reuse a default run's finished
    outputs or object caches."""
    from pathlib import Path

    from annotator.label import propagate
    from pipelines.pair import pipeline

    example = Path(__file__).parent.parent / "examples" / "pair_0000"
    inputs = pipeline.Inputs(example / "query.mp4", example / "auxiliary.mp4", example / "reference.mp4")
    confs = [pipeline.make_conf("default"), pipeline.make_conf("default", restrict_masks=False),
             pipeline.make_conf("default", refine_masks=False)]
    assert len({inputs.key(conf) for conf in confs}) == 3
    assert [(c["propagate"]["restrict_masks"], c["propagate"]["refine_masks"]) for c in confs] == \
        [(True, True), (False, True), (True, False)]  # in the propagation conf: every object's cache key
    assert propagate.confs["default"]["restrict_masks"] is True and propagate.confs["default"]["refine_masks"] is True


def test_segment_every_is_a_propagation_setting_and_the_option_says_its_default():
    """``annotate pair --segment-every N`` lands in the propagation conf (every object's cache key, and the run's);
    left out, the conf's default, which the option's help names."""
    from pathlib import Path

    from annotator.cli import options
    from annotator.cli import build_parser
    from annotator.label import propagate
    from pipelines.pair import pipeline

    example = Path(__file__).parent.parent / "examples" / "pair_0000"
    inputs = pipeline.Inputs(example / "query.mp4", example / "auxiliary.mp4", example / "reference.mp4")
    default, every = pipeline.make_conf("default"), pipeline.make_conf("default", segment_every=1)
    assert default["propagate"]["segment_every"] == propagate.confs["default"]["segment_every"] == \
        options.SEGMENT_EVERY
    assert every["propagate"]["segment_every"] == 1 and inputs.key(every) != inputs.key(default)
    args = build_parser().parse_args(["pair", "--query", "q", "--aux", "a", "--out", "o", "--segment-every", "3"])
    assert args.segment_every == 3
    with pytest.raises(SystemExit):
        build_parser().parse_args(["pair", "--query", "q", "--aux", "a", "--out", "o", "--segment-every", "0"])


def _object_scene() -> tuple[np.ndarray, np.ndarray]:
    """A noisy grey frame with a noisy red block, and the block's exact mask."""
    rng = np.random.default_rng(1)
    image = rng.integers(90, 130, (100, 140, 3)).astype(np.uint8)
    truth = np.zeros((100, 140), bool)
    truth[30:70, 40:100] = True
    image[truth] = np.clip(rng.normal((190, 40, 40), 12, (truth.sum(), 3)), 0, 255).astype(np.uint8)
    return image, truth


def test_refinement_moves_the_boundary_to_the_edge_within_its_band():
    from annotator.metrics import iou
    from annotator.segment import refine

    image, truth = _object_scene()
    off = np.zeros_like(truth)
    off[32:71, 43:98] = True  # the model's mask: 2-3 px short on three sides, 1 px over the bottom
    assert iou(off, truth) < 0.9
    out = refine.grabcut(image, off)
    assert iou(out, truth) > 0.98
    band = cv2.dilate(off.astype(np.uint8), np.ones((2 * refine.BAND + 3,) * 2, np.uint8)).astype(bool)
    assert not (out & ~band).any()  # nothing added beyond the band
    # a negative click is background whatever the colours say; a positive one object
    held = refine.grabcut(image, off, points=[[60, 50], [41, 31]], labels=[0, 1])
    assert not held[50, 60] and held[31, 41]
    assert not refine.grabcut(image, np.zeros_like(truth)).any()


def test_a_large_objects_boundary_is_refined_at_a_smaller_scale_within_its_band(monkeypatch):
    """A window over ``MAX_WINDOW_PX`` is cut at a reduced scale (GrabCut's cost grows with it): the boundary still
    goes to the edge, and nothing beyond the band's reach at full size changes."""
    from annotator.metrics import iou
    from annotator.segment import refine

    rng = np.random.default_rng(2)
    image = rng.integers(90, 130, (560, 800, 3)).astype(np.uint8)
    truth = np.zeros((560, 800), bool)
    truth[120:420, 200:600] = True
    image[truth] = np.clip(rng.normal((190, 40, 40), 12, (truth.sum(), 3)), 0, 255).astype(np.uint8)
    off = np.zeros_like(truth)
    off[123:424, 204:596] = True  # 3-4 px short on three sides, 4 px over the bottom
    assert (420 * 1.6) ** 2 > refine.MAX_WINDOW_PX and iou(off, truth) < 0.98
    cut, sizes = cv2.grabCut, []
    monkeypatch.setattr(cv2, "grabCut", lambda img, *a: (sizes.append(img.shape[0] * img.shape[1]), cut(img, *a))[1])
    out = refine.grabcut(image, off)
    assert sizes and max(sizes) <= 1.01 * refine.MAX_WINDOW_PX
    assert iou(out, truth) > 0.99
    scale = np.sqrt(refine.MAX_WINDOW_PX / ((424 - 123 + 2 * 128) * (596 - 204 + 2 * 128)))
    reach = 2 * int(np.ceil(refine.BAND / scale)) + 3
    band = cv2.dilate(off.astype(np.uint8), np.ones((reach, reach), np.uint8)).astype(bool)
    assert not (out & ~band).any()


class _Short(OnnxSegmenter):
    """A stand-in model whose mask stops 2-3 px short of the red block of ``_object_scene``."""

    name = "short"

    def embed(self, image):
        return Embedding({}, image.shape[:2])

    def decode(self, embedding, prompts, multimask):
        mask = np.zeros((100, 140), bool)
        mask[32:71, 43:98] = True
        return [Prediction(mask[None], np.ones(1, np.float32), np.zeros((1, 256, 256), np.float32)) for _ in prompts]


def test_the_predictor_refines_unless_told_not_to():
    from annotator.metrics import iou

    image, truth = _object_scene()
    box = np.array([38, 28, 101, 71], np.float32)
    for refine, better in ((True, True), (False, False)):
        p = Predictor(_Short(), refine=refine)
        p.set_image(image)
        mask = p.predict(box=box, multimask_output=False).masks[0]
        assert (iou(mask, truth) > 0.98) == better
        p.set_embedding(p.embedding)  # a kept embedding keeps its image: the refinement still reads it
        assert np.array_equal(p.predict(box=box, multimask_output=False).masks[0], mask)
    assert not Predictor(_Short(), restrict=False).refine  # raw masks are raw


class _Sloppy(OnnxSegmenter):
    """A stand-in model whose mask is the red block of ``_object_scene`` grown by 2 px, within the prompt's box;
    it records the boxes it is prompted with."""

    name = "sloppy"

    def __init__(self):
        self.boxes = []

    def embed(self, image):
        return Embedding({}, image.shape[:2])

    def decode(self, embedding, prompts, multimask):
        _, truth = _object_scene()
        halo = cv2.dilate(truth.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        out = []
        for p in prompts:
            self.boxes.append(tuple(float(v) for v in p.box))
            x0, y0, x1, y1 = (int(round(v)) for v in p.box)
            mask = np.zeros_like(halo)
            mask[y0:y1, x0:x1] = halo[y0:y1, x0:x1]
            out.append(Prediction(mask[None], np.ones(1, np.float32), np.zeros((1, 256, 256), np.float32)))
        return out


class _StillCamera:
    """Three identical frames of ``_object_scene`` and the same features in each (the camera does not move)."""

    name, size, source_size, source_indices = "query", (140, 100), (140, 100), [0, 1, 2]
    scale, working_frame = FrameSet.scale, FrameSet.working_frame  # the real frame set's transforms

    def __init__(self):
        rng = np.random.default_rng(0)
        xs, ys = np.meshgrid(np.arange(5, 140, 10), np.arange(5, 100, 10))
        self.points = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32)
        d = rng.normal(size=(len(self.points), 32)).astype(np.float32)
        self.desc = d / np.linalg.norm(d, axis=1, keepdims=True)

    def __len__(self):
        return 3

    def image(self, f):
        return _object_scene()[0]

    def keypoints(self, f):
        return self.points

    def descriptors(self, f):
        return self.desc


def test_a_track_is_carried_by_the_segmenters_own_mask_and_keeps_the_refined_one():
    """Carried by refined boxes, a track shrinks (each refined box a little tighter than the object's last): the
    next frame's box prompt must be the box of the model's mask, while the mask kept is the refined one."""
    from annotator.label import propagate
    from annotator.label.prompts import FramePrompt, ObjectPrompt
    from annotator.metrics import iou

    image, truth = _object_scene()
    model, scene = _Sloppy(), _StillCamera()
    obj = ObjectPrompt(1, "appeared", "query", (FramePrompt(0, (36, 26, 104, 74)),))
    conf = dict(propagate.confs["default"], min_matches=4, segment_every=1)  # the segmenter on every frame
    (track,) = propagate.propagate(conf, Predictor(model, refine=False), scene, scene, [obj], progress=False)
    assert sorted(track.masks) == [0, 1, 2]
    assert all(iou(track.masks[f], truth) > 0.98 for f in track.masks)  # refined: the block itself
    halo_box = (38.0, 28.0, 102.0, 72.0)  # the model's mask: the block grown by 2 px
    assert model.boxes[1] == pytest.approx(halo_box, abs=0.5) and model.boxes[2] == pytest.approx(halo_box, abs=0.5)
    unrefined = dict(conf, refine_masks=False)
    (track,) = propagate.propagate(unrefined, Predictor(_Sloppy(), refine=False), scene, scene, [obj], progress=False)
    assert all(iou(track.masks[f], truth) < 0.9 for f in track.masks)


def test_unrestricted_masks_are_not_refined_in_propagation():
    """``--unrestricted-masks`` keeps the segmenter's raw masks: the refinement (which restricts again) stays
    off, whatever ``refine_masks`` says."""
    from annotator.label import propagate
    from annotator.label.prompts import FramePrompt, ObjectPrompt

    scene = _StillCamera()
    obj = ObjectPrompt(1, "appeared", "query", (FramePrompt(0, (36, 26, 104, 74)),))
    conf = dict(propagate.confs["default"], min_matches=4, restrict_masks=False, refine_masks=True)
    predictor = Predictor(_Sloppy(), restrict=False)
    (track,) = propagate.propagate(conf, predictor, scene, scene, [obj], progress=False)
    predictor.set_image(scene.image(0))
    raw = predictor.predict(box=np.array([36, 26, 104, 74], np.float32), multimask_output=False).masks[0]
    assert np.array_equal(track.masks[0], raw)


class _Panning(_StillCamera):
    """Six frames of the red block seen by a camera panning 4 px a frame: block and features move together."""

    source_indices = list(range(6))
    shift = 4

    def __len__(self):
        return 6

    def truth(self, f):
        _, truth = _object_scene()
        return np.roll(truth, self.shift * f, axis=1)

    def image(self, f):
        image, _ = _object_scene()
        return np.roll(image, self.shift * f, axis=1)

    def keypoints(self, f):
        return self.points + np.array([self.shift * f, 0], np.float32)


class _Wobbling(_Panning):
    """As ``_Panning``, but two of every three features on the block are thrown up to 8 px off the pan on each
    frame: the block does not move as one piece (as a walking person's features do not)."""

    def keypoints(self, f):
        points = super().keypoints(f)
        _, truth = _object_scene()
        on_block = np.flatnonzero(truth[self.points[:, 1].astype(int), self.points[:, 0].astype(int)])
        moved = on_block[np.arange(len(on_block)) % 3 != 0]
        points[moved] += np.random.default_rng(f).uniform(-8, 8, (len(moved), 2)).astype(np.float32)
        return points


class _ExactOnImage(OnnxSegmenter):
    """The red pixels inside the box prompt, and a count of the frames it embeds."""

    name = "exact"

    def __init__(self):
        self.embedded = 0

    def embed(self, image):
        self.embedded += 1
        return Embedding({"red": image[..., 0] > 160}, image.shape[:2])

    def decode(self, embedding, prompts, multimask):
        out = []
        for p in prompts:
            x0, y0, x1, y1 = (int(round(v)) for v in p.box)
            mask = np.zeros_like(embedding.tensors["red"])
            mask[y0:y1, x0:x1] = embedding.tensors["red"][y0:y1, x0:x1]
            out.append(Prediction(mask[None], np.ones(1, np.float32), np.zeros((1, 256, 256), np.float32)))
        return out


def test_a_track_crosses_the_frames_between_segmented_ones_with_its_mask_moved_by_the_features(tmp_path):
    """``segment_every`` 2: the segmenter embeds only every second frame (and the prompted one); on the frames
    between, the mask is the last one moved by the features, here the block where it is; not where the features on
    the mask do not move together."""
    from annotator.label import propagate
    from annotator.label.prompts import FramePrompt, ObjectPrompt
    from annotator.label.tracks import ObjectTrack
    from annotator.metrics import iou

    scene = _Panning()
    obj = ObjectPrompt(1, "appeared", "query", (FramePrompt(1, (36 + 4, 26, 104 + 4, 74)),))
    every = {}
    for n in (1, 2):
        model = _ExactOnImage()
        conf = dict(propagate.confs["default"], min_matches=4, segment_every=n)
        (track,) = propagate.propagate(conf, Predictor(model, refine=False), scene, scene, [obj], progress=False)
        every[n] = model.embedded
        assert sorted(track.masks) == list(range(6)) and track.carried == ({3, 5} if n == 2 else set())
        assert track.record()["frames_segmented"] == 6 - len(track.carried)
        assert all(iou(track.masks[f], scene.truth(f)) > 0.98 for f in track.masks), n
    assert every == {1: 6, 2: 4}  # frames 0, 1 (prompted), 2, 4
    model = _ExactOnImage()  # where most features on the mask disagree with the motion, the segmenter runs after all
    conf = dict(propagate.confs["default"], min_matches=4, segment_every=2)
    (wobbly,) = propagate.propagate(conf, Predictor(model, refine=False), _Wobbling(), _Wobbling(), [obj],
                                    progress=False)
    assert model.embedded == 6 and not wobbly.carried and sorted(wobbly.masks) == list(range(6))
    track.save(tmp_path / "track.npz", "key")  # the cache keeps which frames were carried
    again = ObjectTrack.load(tmp_path / "track.npz", "key", ObjectTrack(1, "appeared", "query"))
    assert again.carried == {3, 5} and again.record()["frames_carried"] == 2
