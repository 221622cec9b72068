import json
import os
from pathlib import Path

import numpy as np
import pytest

from annotator.synth import generate

# Small pairs without nuisances, frames stored losslessly: colours can be compared exactly.
CLEAN = dict(frames=[18, 24], lighting_change=0.0, noise_std=0.0, jpeg_quality=0, motion_blur=0.0, format="frames")


@pytest.fixture(scope="session")
def real_data() -> Path:
    """The project's real test data (``../shared/data/real`` beside the checkout, or
    $VSCD_REAL_DATA); tests that need it are skipped, saying so, where it is not there."""
    root = Path(os.environ.get("VSCD_REAL_DATA", Path(__file__).parents[2] / "shared" / "data" / "real"))
    if not root.is_dir():
        pytest.skip(f"real data not found at {root}; set VSCD_REAL_DATA to its folder")
    return root


@pytest.fixture(scope="session")
def clean_pair(tmp_path_factory) -> Path:
    """One default-preset pair, nuisances off."""
    out = tmp_path_factory.mktemp("synth_clean")
    (pair,) = generate.main(generate.make_conf("default", **CLEAN), out, pairs=1, seed=3, progress=False)
    return pair


@pytest.fixture(scope="session")
def video_pair(tmp_path_factory) -> Path:
    """One default-preset pair as mp4 videos, default nuisances."""
    out = tmp_path_factory.mktemp("synth_video")
    (pair,) = generate.main(generate.make_conf("default", frames=[20, 26]), out, pairs=1, seed=5, progress=False)
    return pair


def load_meta(pair: Path) -> dict:
    return json.loads((pair / "meta.json").read_text())


def read_png(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    return img[..., ::-1] if img.ndim == 3 else img
