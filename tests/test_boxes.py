"""One box convention and the source <-> working transforms, in one place each."""

import numpy as np

from annotator.boxes import box_iou, box_of, clipped, corners
from annotator.ingest import FrameSet


def test_a_masks_box_ends_one_past_its_last_pixel_and_its_corners_on_it():
    mask = np.zeros((10, 12), bool)
    mask[2:5, 3:9] = True
    assert box_of(mask) == (3.0, 2.0, 9.0, 5.0) and box_of(np.zeros((4, 4), bool)) is None
    assert corners(mask).tolist() == [3.0, 2.0, 8.0, 4.0]
    assert box_iou((0, 0, 2, 2), (1, 0, 3, 2)) == 1 / 3 and box_iou((0, 0, 1, 1), (2, 2, 3, 3)) == 0.0
    assert clipped((-5, 2, 20, 30), (12, 10)) == (0.0, 2, 12.0, 10.0)


def test_source_and_working_pixels_and_frames_convert_both_ways(tmp_path):
    fs = FrameSet("query", tmp_path, "query.mp4", [0, 3, 6, 9], (320, 240), (640, 480), 30.0, 10)
    assert fs.scale == (0.5, 0.5)
    assert fs.to_working((100, 50, 300, 250)) == (50.0, 25.0, 150.0, 125.0)
    assert fs.to_source(fs.to_working((100, 50, 300, 250))) == (100.0, 50.0, 300.0, 250.0)
    assert fs.working_frame(4) == 1 and fs.working_frame(100) == 3
    assert fs.working_frame_of(6) == 2 and fs.working_frame_of(7) is None
