"""Recording ingest: one interface for videos and folders, sampling, caching, bad input."""

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from annotator import ingest
from annotator.cli import main as cli
from annotator.errors import InputError
from annotator.io.recording import ImageFolderRecording, VideoRecording, open_recording


def _frames(n, w=64, h=48):
    rng = np.random.default_rng(0)
    return [rng.integers(0, 255, (h, w, 3), dtype=np.uint8) for _ in range(n)]


def _write_folder(path: Path, frames, pattern="frame_{}.png"):
    path.mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(frames):
        cv2.imwrite(str(path / pattern.format(i)), f[..., ::-1])
    return path


def _write_video(path: Path, frames, fps=12.0, fourcc="mp4v"):
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    for f in frames:
        vw.write(f[..., ::-1].copy())
    vw.release()
    return path


def test_folder_is_sorted_naturally_and_streams_exact_frames(tmp_path):
    frames = _frames(12)
    rec = open_recording(_write_folder(tmp_path / "f", frames))
    assert isinstance(rec, ImageFolderRecording)
    assert rec.num_frames == 12 and rec.size == (64, 48) and rec.fps is None
    assert [p.name for p in rec.files[:3]] == ["frame_0.png", "frame_1.png", "frame_2.png"]
    assert rec.files[10].name == "frame_10.png"  # not after frame_1
    got = dict(rec.frames([2, 10]))
    assert np.array_equal(got[10], frames[10]) and np.array_equal(got[2], frames[2])


@pytest.mark.parametrize("ext,fourcc", [(".mp4", "mp4v"), (".avi", "MJPG")])
def test_video_metadata_and_frames(tmp_path, ext, fourcc):
    frames = [np.full((48, 64, 3), 10 * i, np.uint8) for i in range(15)]
    rec = open_recording(_write_video(tmp_path / f"v{ext}", frames, 12.0, fourcc))
    assert isinstance(rec, VideoRecording)
    assert rec.num_frames == 15 and rec.size == (64, 48) and rec.fps == pytest.approx(12.0)
    got = list(rec.frames([0, 7, 7, 14]))
    assert [i for i, _ in got] == [0, 7, 7, 14]
    for i, f in got:  # lossy codecs: flat frames stay within a few levels
        assert abs(float(f.mean()) - 10 * i) < 4


def test_keyframes_follow_the_papers_rule():
    assert ingest.keyframe_indices(100, 5) == [0, 25, 50, 74, 99]  # round half to even, as numpy
    assert ingest.keyframe_indices(100, 32) == np.linspace(0, 99, 32).round().astype(int).tolist()
    short = ingest.keyframe_indices(10, 32)  # a short video repeats ids
    assert len(short) == 32 and short[0] == 0 and short[-1] == 9 and len(set(short)) == 10


def test_sampling_by_stride_and_time():
    assert ingest.sample_indices(10, None, stride=3) == [0, 3, 6, 9]
    assert ingest.sample_indices(30, 10.0, every_s=0.5) == [0, 5, 10, 15, 20, 25]
    with pytest.raises(InputError, match="no frame rate"):
        ingest.sample_indices(30, None, every_s=0.5, source="frames/")
    with pytest.raises(InputError, match="one sampling rule"):
        ingest.sample_indices(30, 10.0, stride=2, keyframes=4)


def test_working_size_keeps_aspect():
    assert ingest.working_size((1280, 960), 640) == (640, 480)
    assert ingest.working_size((480, 1000), 500) == (240, 500)
    assert ingest.working_size((320, 240), 640) == (320, 240)


def test_ingest_caches_working_frames_and_reuses_them(tmp_path, monkeypatch):
    frames = _frames(9, 128, 96)
    src = _write_folder(tmp_path / "query", frames)
    fs = ingest.main({"keyframes": 4, "max_side": 64}, src, tmp_path / "out", progress=False)
    assert len(fs) == 4 and fs.size == (64, 48) and fs.source_indices == [0, 3, 5, 8]
    expected = cv2.resize(frames[3], (64, 48), interpolation=cv2.INTER_AREA)
    assert np.array_equal(fs.image(1), expected)
    # a rerun must not decode: make decoding impossible and call again
    monkeypatch.setattr(ImageFolderRecording, "frames", lambda *a, **k: pytest.fail("decoded again"))
    again = ingest.main({"keyframes": 4, "max_side": 64}, src, tmp_path / "out", progress=False)
    assert again.source_indices == fs.source_indices
    # other settings invalidate the cache
    monkeypatch.undo()
    other = ingest.main({"stride": 2, "max_side": 64}, src, tmp_path / "out", progress=False)
    assert other.source_indices == [0, 2, 4, 6, 8]


def test_failed_ingest_leaves_the_previous_cache_intact(tmp_path):
    src = _write_folder(tmp_path / "rec", _frames(4))
    ok = ingest.main({"stride": 1}, src, tmp_path / "out", progress=False)
    (src / "frame_2.png").write_bytes(b"\x89PNG broken")
    with pytest.raises(InputError, match="frame_2.png"):
        ingest.main({"stride": 1}, src, tmp_path / "out", progress=False)
    assert json.loads((ok.root / "index.json").read_text())["source_indices"] == [0, 1, 2, 3]
    assert not [p for p in ok.root.parent.iterdir() if p.name.startswith(".")]


def _cli_error(capsys, *argv):
    code = cli(list(map(str, argv)))
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err
    return err


def test_bad_inputs_give_one_line_errors_naming_the_input(tmp_path, capsys):
    out = tmp_path / "out"
    err = _cli_error(capsys, "ingest", tmp_path / "missing.mp4", "--out", out)
    assert "missing.mp4" in err and "no such file" in err

    corrupt = tmp_path / "corrupt.mp4"
    corrupt.write_bytes(os.urandom(5000))
    assert "corrupt.mp4" in _cli_error(capsys, "ingest", corrupt, "--out", out)

    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    assert "empty.mp4" in _cli_error(capsys, "ingest", empty, "--out", out)

    (tmp_path / "no_images").mkdir()
    (tmp_path / "no_images" / "notes.txt").write_text("x")
    assert "holds no images" in _cli_error(capsys, "ingest", tmp_path / "no_images", "--out", out)

    mixed = _write_folder(tmp_path / "mixed", _frames(2))
    cv2.imwrite(str(mixed / "frame_9.png"), np.zeros((10, 20, 3), np.uint8))
    err = _cli_error(capsys, "ingest", mixed, "--out", out)
    assert "mixed sizes" in err and "frame_9.png" in err

    bad = _write_folder(tmp_path / "bad", _frames(2))
    (bad / "frame_5.jpg").write_bytes(b"not a jpeg")
    assert "frame_5.jpg" in _cli_error(capsys, "ingest", bad, "--out", out)

    assert "no frame rate" in _cli_error(capsys, "ingest", _write_folder(tmp_path / "ok", _frames(3)),
                                         "--out", out, "--every", "0.5")


def test_truncated_video_names_the_frame_that_failed(tmp_path):
    path = _write_video(tmp_path / "t.avi", [np.full((48, 64, 3), 3 * i, np.uint8) for i in range(30)], 10, "MJPG")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    rec = open_recording(path)
    with pytest.raises(InputError, match=r"t\.avi: frame \d+ of \d+ could not be decoded"):
        for _ in rec.frames():
            pass


def test_cli_ingest_prints_a_summary(tmp_path, capsys):
    src = _write_video(tmp_path / "clip.mp4", _frames(20), 10.0)
    assert cli(["-q", "ingest", str(src), "--out", str(tmp_path / "o"), "--every", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "20 frames" in out and "10 fps" in out and "4 working frames" in out  # 2 s at one frame per 0.5 s
