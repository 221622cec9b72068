"""The fault suite: one test per class of bad input or environment fault (README, "Reliability").
Each runs the real command line on tiny inputs and checks the outcome a user sees: a one-line
error naming the input (no traceback), a non-zero exit, and no user file lost or replaced."""

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from annotator import ingest
from annotator.cli import main as cli
from annotator.errors import InputError
from annotator.io.atomic import MANIFEST, atomic_dir, remove_stale_temporaries
from annotator.synth import generate

TINY = dict(frames=[8, 10], size=[96, 72], changes=[2, 2])


@pytest.fixture(scope="module")
def tiny_pair(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    (pair,) = generate.main(generate.make_conf("default", **TINY), out, pairs=1, seed=11, progress=False)
    return pair


@pytest.fixture
def user_folder(tiny_pair, tmp_path):
    """A user's folder: the pair's two videos and a notes file of theirs."""
    folder = tmp_path / "mine"
    folder.mkdir()
    for name in ("reference.mp4", "query.mp4"):
        shutil.copy(tiny_pair / name, folder / name)
    (folder / "notes.txt").write_text("my notes")
    return folder


def _snapshot(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _one_line_error(capsys, *needles):
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    for needle in needles:
        assert needle in err, err
    return err


# 1. data loss ---------------------------------------------------------------------------------

def test_outputs_never_replace_what_the_command_did_not_write(user_folder, tmp_path, capsys):
    before = _snapshot(user_folder)
    ref, query = str(user_folder / "reference.mp4"), str(user_folder / "query.mp4")
    predict = ["-q", "predict", "--ref", ref, "--query", query, "--keyframes", "2", "--out"]
    assert cli(predict + [str(user_folder)]) == 2  # the folder of the inputs
    _one_line_error(capsys, str(user_folder), "contains the input")
    assert cli(["-q", "score", "--labels", str(tmp_path), "--model", "bundled", "--ref", ref, "--query", query,
                "--out", str(user_folder)]) == 2
    _one_line_error(capsys, "contains the input")
    assert cli(predict + [str(user_folder / "notes.txt")]) == 2  # a plain file
    _one_line_error(capsys, "is a file")
    assert cli(predict + [str(user_folder), "--force"]) == 2  # --force never replaces an input
    _one_line_error(capsys, "contains the input")
    assert _snapshot(user_folder) == before

    out = tmp_path / "pred"
    assert cli(predict + [str(out)]) == 0
    assert json.loads((out / MANIFEST).read_text())["kind"] == "predict"
    assert cli(predict + [str(out)]) == 0  # its own earlier output is replaced
    (out / "masks" / "mine.png").write_bytes(b"x")  # a file someone added
    assert cli(predict + [str(out)]) == 2
    _one_line_error(capsys, str(out), "mine.png", "--force")
    assert (out / "masks" / "mine.png").read_bytes() == b"x"
    capsys.readouterr()


def test_force_replaces_a_foreign_output_folder(tiny_pair, tmp_path):
    out = tmp_path / "pred"
    out.mkdir()
    (out / "old.txt").write_text("old")
    args = ["-q", "predict", "--ref", str(tiny_pair / "reference.mp4"), "--query", str(tiny_pair / "query.mp4"),
            "--keyframes", "2", "--out", str(out)]
    assert cli(args) == 2 and (out / "old.txt").is_file()
    assert cli(args + ["--force"]) == 0 and not (out / "old.txt").exists() and (out / "masks").is_dir()


def test_synth_refuses_a_pair_made_with_other_settings(tmp_path, capsys):
    base = ["-q", "synth", "--out", str(tmp_path), "--frames", "8-10", "--size", "96x72"]
    assert cli(base + ["--changes", "1"]) == 0
    pair = tmp_path / "pair_0000"
    (pair / "mine.txt").write_text("mine")
    before = _snapshot(pair)
    assert cli(base + ["--changes", "1"]) == 0  # same settings: kept, nothing written
    assert cli(base + ["--changes", "2"]) == 2
    _one_line_error(capsys, str(pair), "other settings", "--force")
    assert _snapshot(pair) == before


# 2. writes outside the output folder -----------------------------------------------------------

def test_names_from_user_input_stay_inside_the_output_folder(tiny_pair, tmp_path, capsys, monkeypatch):
    victim = tmp_path / "victim_dir"
    victim.mkdir()
    (victim / "precious.txt").write_text("precious")
    out = tmp_path / "a" / "b"
    for name in ("../../victim_dir", str(victim), ".", ".."):
        with pytest.raises(SystemExit) as e:
            cli(["-q", "ingest", str(tiny_pair / "query.mp4"), "--out", str(out), "--name", name])
        assert e.value.code == 2
        assert "--name" in capsys.readouterr().err
    assert (victim / "precious.txt").read_text() == "precious"
    frames = tmp_path / "frames_dir"
    frames.mkdir()
    for i in range(4):
        cv2.imwrite(str(frames / f"{i}.png"), np.full((20, 30, 3), 40 * i, np.uint8))
    monkeypatch.chdir(frames)
    assert cli(["-q", "ingest", ".", "--out", str(out)]) == 0  # the input named "."
    assert sorted(p.name for p in (out / "frames").iterdir()) == ["frames_dir"]
    assert ingest.cache_name("../../x y") == "x_y" and ingest.cache_name("..") == "recording"


# 3. unbounded work -----------------------------------------------------------------------------

def test_sampling_never_asks_for_more_frames_than_the_recording_has(tiny_pair, tmp_path, capsys):
    from vscd_model.predict import read_keyframes

    n = len(list((tiny_pair / "gt" / "labels.json").parent.glob("masks/*.png")))
    assert cli(["-q", "ingest", str(tiny_pair / "query.mp4"), "--out", str(tmp_path), "--keyframes", "5000"]) == 0
    assert len(list((tmp_path / "frames" / "query").glob("*.png"))) == n
    idx, images = read_keyframes(tiny_pair / "query.mp4", 3000)
    assert idx == list(range(n)) and len(images) == n
    for args in (["--keyframes", "1000000000"], ["--max-side", "100000"]):
        with pytest.raises(SystemExit):
            cli(["-q", "ingest", str(tiny_pair / "query.mp4"), "--out", str(tmp_path)] + args)
    with pytest.raises(SystemExit):
        cli(["-q", "synth", "--out", str(tmp_path / "s"), "--size", "100000x100000"])
    assert "--size" in capsys.readouterr().err and not (tmp_path / "s").exists()


# 4. every option validated before any work -----------------------------------------------------

BAD_OPTIONS = [
    ("ingest REC --out O", "--max-side -5"), ("ingest REC --out O", "--max-side 3"), ("ingest REC --out O", "--fps -5"),
    ("ingest REC --out O", "--stride 0"), ("ingest REC --out O", "--every 0"), ("ingest REC --out O", "--fps nan"),
    ("match --query REC --target REC --out O", "--intrinsics 0,0,0,0"),
    ("match --query REC --target REC --out O", "--intrinsics 1,2,3"),
    ("match --query REC --target REC --out O", "--max-side 0"),
    ("synth --out O", "--noise nan"), ("synth --out O", "--jpeg-quality 200"), ("synth --out O", "--pairs -1"),
    ("synth --out O", "--pairs 0"), ("synth --out O", "--seed -1"), ("synth --out O", "--frames 0-0"),
    ("synth --out O", "--changes 5-2"), ("synth --out O", "--size 0x0"), ("synth --out O", "--viewpoint 2"),
    ("synth --out O", "--lighting-change -1"), ("synth --out O", "--motion-blur inf"),
    ("synth --out O", "--aux-perturbation -1"),
    ("predict --ref REC --query REC --out O", "--threshold 2"), ("predict --ref REC --query REC --out O",
                                                                 "--threshold nan"),
    ("predict --ref REC --query REC --out O", "--min-area 5"), ("predict --ref REC --query REC --out O",
                                                                "--keyframes 0"),
    ("score --labels O --pred O", "--resolution 1"), ("score --labels O --pred O", "--flag-threshold -1"),
    ("score --labels O --pred O", "--flag-threshold 2"), ("score --labels O --model bundled --ref REC --query REC",
                                                          "--keyframes 0"),
    ("eval model", "--keyframes 0"), ("eval model", "--pairs 0"), ("eval segmenter", "--pairs 0"),
    ("eval matching", "--seed -1"), ("bench model", "--keyframes 0"), ("bench model", "--repeats 0"),
    ("bench model", "--threads 0"), ("bench matching", "--lengths 0"), ("bench synth", "--pairs 0"),
    ("train model --out O", "--iters 0"), ("train model --out O", "--lr nan"), ("train model --out O", "--lr -1"),
]


@pytest.mark.parametrize("command,bad", BAD_OPTIONS)
def test_invalid_options_are_refused_before_any_work(command, bad, tiny_pair, tmp_path, capsys):
    out = tmp_path / "out"
    argv = command.replace("REC", str(tiny_pair / "query.mp4")).replace("O", str(out)).split() + bad.split()
    with pytest.raises(SystemExit) as e:
        cli(["-q"] + argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert bad.split()[0] in err and "Traceback" not in err
    assert not out.exists()


def test_a_missing_model_is_reported_before_generating(tmp_path, capsys):
    t0 = time.perf_counter()
    assert cli(["-q", "eval", "model", "--model", str(tmp_path / "nowhere"), "--pairs", "1",
                "--work", str(tmp_path / "work")]) == 2
    _one_line_error(capsys, "nowhere", "not a VSCDNet model folder")
    assert not (tmp_path / "work" / "pairs").exists() and time.perf_counter() - t0 < 30


def test_a_missing_proposals_model_is_reported_before_any_work(tiny_pair, tmp_path, capsys):
    for argv in (["pair", "--query", str(tiny_pair / "query.mp4"), "--aux", str(tiny_pair / "auxiliary.mp4"),
                  "--out", str(tmp_path / "out")], ["eval", "labels", "--pairs", "1", "--work", str(tmp_path / "out")]):
        assert cli(["-q", *argv, "--proposals-model", str(tmp_path / "nowhere")]) == 2
        _one_line_error(capsys, "nowhere", "not a VSCDNet model folder")
        assert not (tmp_path / "out").exists()


# 5. environment faults -------------------------------------------------------------------------

def test_environment_faults_are_one_line_errors(tiny_pair, tmp_path, capsys, monkeypatch):
    query = str(tiny_pair / "query.mp4")
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if "readonly" in str(p) else real_access(p, mode))
    (tmp_path / "readonly").mkdir()
    assert cli(["-q", "ingest", query, "--out", str(tmp_path / "readonly" / "o")]) == 2
    _one_line_error(capsys, "readonly", "permission denied")
    shutil.copy(query, tmp_path / "readonly_video.mp4")
    assert cli(["-q", "ingest", str(tmp_path / "readonly_video.mp4"), "--out", str(tmp_path / "o")]) == 2
    _one_line_error(capsys, "readonly_video.mp4", "permission denied")
    monkeypatch.undo()

    def full_disk(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "o" / "frames"))
    monkeypatch.setattr(ingest, "write_image", full_disk)
    assert cli(["-q", "ingest", query, "--out", str(tmp_path / "o")]) == 1
    _one_line_error(capsys, "no space left", str(tmp_path / "o"))
    assert not (tmp_path / "o" / "frames" / "query").exists()  # nothing half-written
    assert not [p for p in (tmp_path / "o" / "frames").iterdir()]


def test_corrupt_caches_are_recomputed_saying_so(tiny_pair, tmp_path, capsys):
    from annotator.matching import chain

    recs = {"query": tiny_pair / "query.mp4", "auxiliary": tiny_pair / "auxiliary.mp4"}
    first = chain.main(chain.confs["default"], recs, tmp_path, targets=("auxiliary",), progress=False)
    rows = chain.match_rows(first, "auxiliary")
    with open(tmp_path / "features" / "query" / "descriptors.npy", "r+b") as f:
        f.truncate(100)
    (tmp_path / "matches" / "query_to_auxiliary.json").write_text("{bad")
    (tmp_path / "frames" / "auxiliary" / "index.json").write_text("{")
    capsys.readouterr()
    again = chain.main(chain.confs["default"], recs, tmp_path, targets=("auxiliary",), progress=False)
    err = capsys.readouterr().err
    for what in ("frame cache", "feature cache", "match cache"):
        assert f"corrupt {what}" in err
    assert chain.match_rows(again, "auxiliary") == rows


def test_a_damaged_npz_cache_is_recomputed(tiny_pair, tmp_path, capsys):
    from annotator.label.tracks import ObjectTrack
    from annotator.matching import chain

    damaged = b"PK\x03\x04 not a zip archive"  # numpy raises zipfile.BadZipFile: no OSError, no ValueError
    (tmp_path / "track.npz").write_bytes(damaged)
    assert ObjectTrack.load(tmp_path / "track.npz", "key", ObjectTrack(1, "appeared", "query")) is None
    recs = {"query": tiny_pair / "query.mp4", "auxiliary": tiny_pair / "auxiliary.mp4"}
    first = chain.main(chain.confs["default"], recs, tmp_path, targets=("auxiliary",), progress=False)
    rows = chain.match_rows(first, "auxiliary")
    (tmp_path / "matches" / "query_to_auxiliary.verified.npz").write_bytes(damaged)
    capsys.readouterr()
    again = chain.main(chain.confs["default"], recs, tmp_path, targets=("auxiliary",), progress=False)
    assert "corrupt match cache" in capsys.readouterr().err
    assert chain.match_rows(again, "auxiliary") == rows


def test_malformed_meta_and_wrong_onnx_encoder(tiny_pair, tmp_path, capsys):
    pair = tmp_path / "pair"
    shutil.copytree(tiny_pair, pair)
    (pair / "meta.json").write_text("{not json")
    assert cli(["-q", "export-paper", "--data", str(pair), "--out", str(tmp_path / "x")]) == 2
    _one_line_error(capsys, "meta.json", "malformed")
    model = tmp_path / "model"
    from annotator.segment.onnx_models import BUNDLED_DIR
    from vscd_model.build import BUNDLED_DIR as MODEL_DIR

    shutil.copytree(MODEL_DIR, model)
    shutil.copy(BUNDLED_DIR / "decoder.onnx", model / "encoder.onnx")  # a wrong model
    assert cli(["-q", "predict", "--ref", str(tiny_pair / "reference.mp4"), "--query", str(tiny_pair / "query.mp4"),
                "--out", str(tmp_path / "p"), "--model", str(model)]) == 2
    _one_line_error(capsys, "encoder.onnx", "not a VSCDNet frame encoder")


# 6. scores that cannot be trusted --------------------------------------------------------------

def test_untrustworthy_scores_are_refused(tmp_path, capsys):
    data = tmp_path / "data"
    pairs = generate.main(generate.make_conf("default", **TINY), data, pairs=2, seed=4, progress=False)
    preds = []
    for pair in pairs:
        preds.append(tmp_path / "pred" / pair.name)
        assert cli(["-q", "predict", "--ref", str(pair / "reference.mp4"), "--query", str(pair / "query.mp4"),
                    "--keyframes", "3", "--out", str(preds[-1])]) == 0
    capsys.readouterr()
    assert cli(["-q", "score", "--labels", str(pairs[0]), "--pred", str(preds[0])]) == 0
    out = capsys.readouterr().out
    labelled = len(list((pairs[0] / "gt" / "masks").glob("*.png")))
    assert f"scored the 3 of {labelled} labelled frames" in out
    assert json.loads(out.splitlines()[-1])["pairs"][0]["same_query_recording"] is True
    assert cli(["-q", "score", "--labels", str(pairs[0]), "--pred", str(preds[1])]) == 2  # swapped pairs
    _one_line_error(capsys, str(preds[1]), "not the query")
    from annotator import score

    with pytest.raises(InputError, match="resolution 1"):
        score.main(pairs[0], preds[0], resolution=1)


# 7. signals ------------------------------------------------------------------------------------

def test_sigterm_discards_partial_output_and_stale_temporaries_are_removed(tmp_path):
    out = tmp_path / "s"
    proc = subprocess.Popen([sys.executable, "-m", "annotator.cli", "-q", "synth", "--out", str(out),
                             "--frames", "400-400", "--size", "64x48"], stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline and not list(out.glob(".pair_0000.*.tmp")):
        time.sleep(0.1)
    assert list(out.glob(".pair_0000.*.tmp")), "the run never started writing"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143 and "Traceback" not in err and "interrupted" in err
    assert list(out.iterdir()) == []

    final = tmp_path / "result"  # what a SIGKILLed run leaves: a temporary of a process now gone
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".result.{dead.pid}.tmp"
    (stale / "sub").mkdir(parents=True)
    with atomic_dir(final, "test") as tmp:
        (tmp / "a.txt").write_text("a")
    assert not stale.exists() and (final / "a.txt").is_file()
    old = tmp_path / f".result.{dead.pid}.old"  # killed between the two renames: the result comes back
    final.rename(old)
    assert remove_stale_temporaries(final) == [old] and (final / "a.txt").is_file()


def test_a_swallowed_sigterm_still_stops_the_next_result_and_the_command(tmp_path, monkeypatch, capsys):
    """A signal handler can run inside a ``__del__``, where Python prints the exception it raises and goes on:
    the SIGTERM must still keep every later result from being committed, and end the command as terminated."""
    import threading

    from annotator.errors import Terminated
    from annotator.io import atomic

    monkeypatch.setattr(atomic, "_terminated", threading.Event())
    try:
        atomic.terminate()
    except Terminated:
        pass  # swallowed, as an exception raised inside __del__ is
    with pytest.raises(Terminated):
        with atomic_dir(tmp_path / "out", "test") as tmp:
            (tmp / "a.txt").write_text("a")
    with pytest.raises(Terminated):
        with atomic.atomic_file(tmp_path / "f.json") as tmp:
            tmp.write_text("{}")
    assert list(tmp_path.iterdir()) == []
    assert cli(["-q", "synth", "--out", str(tmp_path / "s"), "--frames", "8-8", "--size", "64x48"]) == 143
    assert "interrupted" in capsys.readouterr().err and list((tmp_path / "s").iterdir()) == []


# 9. small ones ---------------------------------------------------------------------------------

def test_output_folders_respect_the_umask(tmp_path):
    previous = os.umask(0o022)
    try:
        with atomic_dir(tmp_path / "out", "test") as tmp:
            (tmp / "f").write_text("x")
    finally:
        os.umask(previous)
    assert (tmp_path / "out").stat().st_mode & 0o777 == 0o755


def test_default_caches_are_the_user_cache_not_the_working_folder():
    from annotator.cli import build_parser
    from annotator.cli.options import USER_CACHE

    parser = build_parser()
    assert parser.parse_args(["eval", "model"]).cache == USER_CACHE / "vscd"
    assert parser.parse_args(["train", "segmenter", "--out", "x"]).cache == USER_CACHE / "segmenter"


def test_reconstruction_summary_states_its_reason_once():
    from annotator.reconstruction import reconstruct

    ok = {"ok": True, "reason": "70 keyframes registered", "registered": {"query": 66, "target": 1},
          "frames": {"query": 66, "target": 1}}
    line = reconstruct.summary_line(ok)
    assert line.count("registered") == 1 and "query 66/66" in line
    failed = reconstruct.summary_line(dict(ok, ok=False, reason="no keyframe of target registered"))
    assert failed.startswith("reconstruction failed") and failed.count("registered") == 1
