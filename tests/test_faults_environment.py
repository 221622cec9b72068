"""The fault suite, part 3: full disks, a user's files in --out, recordings a labels folder names, signals in
native code, the tracebacks that were left, the review viewer, security and start-up (README, "Reliability").
Each runs the real command line and checks what a user sees."""

import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from annotator.cli import main as cli
from annotator.errors import InputError
from annotator.synth import generate

TINY = dict(frames=[8, 10], size=[96, 72], changes=[2, 2])
PAIR = ["--no-proposals", "--warp", "homography"]


@pytest.fixture(scope="module")
def tiny_pair(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny3")
    (pair,) = generate.main(generate.make_conf("default", **TINY), out, pairs=1, seed=13, progress=False)
    return pair


def _pair_args(pair: Path, out: Path, *extra) -> list[str]:
    return ["-q", "pair", "--query", str(pair / "query.mp4"), "--aux", str(pair / "auxiliary.mp4"),
            "--ref", str(pair / "reference.mp4"), *PAIR, "--out", str(out), *extra]


def _one_line_error(text: str, *needles) -> str:
    lines = [line for line in text.strip().splitlines() if line.strip()]
    assert "Traceback" not in text and len(lines) == 1, text
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def _temporaries(folder: Path) -> list[Path]:
    return [p for p in folder.rglob(".*") if ".tmp" in p.name or ".old" in p.name]


# 1. a full disk --------------------------------------------------------------------------------

FILL = """
set -u
mount -t tmpfs -o size=24m tmpfs "$DISK" || exit 97
{cli} {args} > /dev/null 2>&1 || exit 98
labels_kb=$(du -sk "$DISK/out/labels" | cut -f1)
stat -c %s "$DISK/out/review.rrd" > "$RESULT/review_bytes"
levels="0 $((labels_kb / 2)) $((labels_kb + 40))"  # KiB left free: fails in the labels, then in the review
echo $levels > "$RESULT/levels"
for keep in $levels; do
  rm -f "$DISK/filler"; rm -rf "$DISK/out/labels" "$DISK/out/review.rrd" "$DISK/out/summary.json"
  avail=$(df --output=avail -k "$DISK" | tail -1)
  dd if=/dev/zero of="$DISK/filler" bs=1k count=$((avail - keep)) 2> /dev/null
  timeout 120 {cli} {args} > /dev/null 2> "$RESULT/err_$keep"; echo $? > "$RESULT/rc_$keep"
  find "$DISK/out" -name '.*.tmp*' -o -name '.*.old' > "$RESULT/tmp_$keep"
done
"""


def test_a_full_disk_is_one_line_naming_the_disk_never_a_hang(tiny_pair, tmp_path):
    """The labels and the review (Rerun's writer) on a disk that fills while they are written: exit 1 with one line
    naming the disk and the file the user knows (not a temporary), nothing half-written left behind."""
    if shutil.which("unshare") is None or subprocess.run(["unshare", "-rm", "true"]).returncode != 0:
        pytest.skip("no unshare -rm here: a private tmpfs needs a mount namespace")
    disk, result = tmp_path / "disk", tmp_path / "result"
    disk.mkdir()
    result.mkdir()
    script = FILL.format(cli=f"{sys.executable} -m annotator.cli",
                         args=" ".join(_pair_args(tiny_pair, disk / "out")))
    env = dict(os.environ, DISK=str(disk), RESULT=str(result))
    done = subprocess.run(["unshare", "-rm", "sh", "-c", script], env=env, timeout=600)
    assert done.returncode == 0, done.returncode
    assert int((result / "review_bytes").read_text()) > 40 * 1024 * 2, "the review must not fit in what is left"
    failed_on = []
    for k in (result / "levels").read_text().split():
        err = (result / f"err_{k}").read_text()
        line = _one_line_error(err, "no space left on the device", f"({disk})")
        assert (result / f"rc_{k}").read_text().strip() == "1", err
        assert ".tmp" not in line and (result / f"tmp_{k}").read_text() == "", line
        failed_on.append(line)
    assert any("/labels/" in f for f in failed_on) and any("review.rrd" in f for f in failed_on), failed_on


def test_a_reconstruction_that_cannot_fit_is_refused_before_colmap_starts(tiny_pair, tmp_path, capsys, monkeypatch):
    """COLMAP aborts the whole process where it cannot write its database: the space is checked before."""
    from collections import namedtuple

    from annotator.reconstruction import reconstruct

    real = shutil.disk_usage
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(reconstruct.shutil, "disk_usage", lambda p: usage(real(p).total, real(p).total, 1 << 20))
    out = tmp_path / "m"
    assert cli(["-q", "match", "--query", str(tiny_pair / "query.mp4"), "--target", str(tiny_pair / "auxiliary.mp4"),
                "--reconstruct", "--json", "--out", str(out)]) == 1
    _one_line_error(capsys.readouterr().err, str(out / "colmap"), "no space left on the device",
                    "the reconstruction needs about")
    assert not (out / "colmap").exists() and not list(out.glob(".colmap*"))


# 2. a user's files in --out ----------------------------------------------------------------------

def test_pair_never_replaces_a_users_files_or_writes_into_another_commands_output(tiny_pair, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "review.rrd").write_bytes(b"my recording")
    (out / "summary.json").write_text('{"mine": true}')
    (out / "notes.txt").write_text("my notes")
    assert cli(_pair_args(tiny_pair, out)) == 2
    _one_line_error(capsys.readouterr().err, str(out), "--force")
    assert (out / "review.rrd").read_bytes() == b"my recording" and not (out / "labels").exists()
    (out / "review.rrd").unlink()
    assert cli(_pair_args(tiny_pair, out)) == 2  # summary.json still the user's
    _one_line_error(capsys.readouterr().err, "summary.json")
    (out / "summary.json").unlink()
    assert cli(_pair_args(tiny_pair, out)) == 0  # the user's other files stay beside the run
    assert cli(_pair_args(tiny_pair, out)) == 0  # and its own earlier output is replaced
    assert (out / "notes.txt").read_text() == "my notes" and (out / "labels" / "labels.json").is_file()
    capsys.readouterr()

    pred = tmp_path / "pred"
    assert cli(["-q", "predict", "--ref", str(tiny_pair / "reference.mp4"), "--query", str(tiny_pair / "query.mp4"),
                "--keyframes", "2", "--out", str(pred)]) == 0
    before = sorted(p.relative_to(pred) for p in pred.rglob("*"))
    assert cli(_pair_args(tiny_pair, pred)) == 2
    _one_line_error(capsys.readouterr().err, "annotate predict")
    assert sorted(p.relative_to(pred) for p in pred.rglob("*")) == before

    matched = tmp_path / "matched"  # annotate match: its stage folders, likewise
    (matched / "matches").mkdir(parents=True)
    (matched / "matches" / "query_to_target.json").write_text("mine")
    match = ["-q", "match", "--query", str(tiny_pair / "query.mp4"), "--target", str(tiny_pair / "auxiliary.mp4"),
             "--json", "--out", str(matched)]
    assert cli(match) == 2
    _one_line_error(capsys.readouterr().err, "matches", "--force")
    assert (matched / "matches" / "query_to_target.json").read_text() == "mine"
    (matched / "matches" / "query_to_target.json").unlink()
    (matched / "matches").rmdir()
    assert cli(match) == 0 and cli(match) == 0  # its own output: rerun
    capsys.readouterr()

    theirs = tmp_path / "theirs"
    theirs.mkdir()
    (theirs / "summary.json").write_text("{}")
    assert cli(_pair_args(tiny_pair, theirs, "--force")) == 0  # --force: the user asked for it
    assert "objects" in json.loads((theirs / "summary.json").read_text())


# 3. recordings named by a labels folder ----------------------------------------------------------

def test_recordings_a_labels_folder_names_are_trusted_only_beside_it_and_checked_by_content(tiny_pair, tmp_path,
                                                                                         capsys):
    data = tmp_path / "data"
    shutil.copytree(tiny_pair, data)
    run = tmp_path / "run"
    assert cli(_pair_args(data, run)) == 0
    labels = run / "labels"
    export = ["-q", "export-paper", "--labels", str(labels), "--out"]
    capsys.readouterr()
    assert cli(export + [str(tmp_path / "x1")]) == 2  # the recordings lie outside the run: not read unasked
    _one_line_error(capsys.readouterr().err, "outside", "--recordings")
    assert not (tmp_path / "x1").exists()
    assert cli(export + [str(tmp_path / "x2"), "--recordings", str(data)]) == 0
    assert len(list((tmp_path / "x2" / "test" / "run" / "scene1_frames").glob("*.jpg"))) > 0

    index = json.loads((labels / "labels.json").read_text())
    secret = tmp_path / "secret.mp4"  # a labels folder from elsewhere naming another file of the user's
    shutil.copy(data / "reference.mp4", secret)
    (labels / "labels.json").write_text(json.dumps(dict(index, query=str(secret))))
    assert cli(export + [str(tmp_path / "x3"), "--recordings", str(data)]) == 2
    _one_line_error(capsys.readouterr().err, "secret.mp4", "outside")
    assert cli(export + [str(tmp_path / "x3"), "--recordings", str(tmp_path)]) == 2  # allowed, but not its content
    _one_line_error(capsys.readouterr().err, "not the query recording")
    (labels / "labels.json").write_text(json.dumps(index))

    shutil.copy(data / "auxiliary.mp4", data / "query.mp4")  # the query replaced since the labels were made
    assert cli(export + [str(tmp_path / "x4"), "--recordings", str(data)]) == 2
    _one_line_error(capsys.readouterr().err, "query.mp4", "not the query recording")
    assert not (tmp_path / "x4").exists()
    assert cli(export + [str(tmp_path / "x4"), "--query", str(tiny_pair / "query.mp4"), "--ref",
                str(tiny_pair / "reference.mp4")]) == 0  # given on the command line: the right content

    assert cli(["-q", "pair", "--query", str(tiny_pair / "query.mp4"), "--aux", str(tiny_pair / "query.mp4"),
                *PAIR, "--out", str(tmp_path / "same")]) == 2
    _one_line_error(capsys.readouterr().err, "auxiliary recording is the query itself")
    assert not (tmp_path / "same").exists()


# 4. signals in native code ------------------------------------------------------------------------

def _wait_for(condition, seconds: float, what: str) -> None:
    deadline = time.time() + seconds
    while time.time() < deadline and not condition():
        time.sleep(0.05)
    assert condition(), f"never saw {what}"


def test_sigterm_while_pycolmap_runs_is_ours(tiny_pair, tmp_path):
    """Importing pycolmap installs glog's SIGTERM handler (a native stack dump, exit 143, its temporary left):
    ours must stay, so the command ends with its one line and removes the reconstruction's temporary."""
    out = tmp_path / "m"
    cmd = [sys.executable, "-m", "annotator.cli", "-q", "match", "--query", str(tiny_pair / "query.mp4"),
           "--target", str(tiny_pair / "auxiliary.mp4"), "--reconstruct", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _wait_for(lambda: list(out.glob(".colmap.*.tmp")) or proc.poll() is not None, 120, "the reconstruction start")
    assert proc.poll() is None, "finished before the signal"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    _one_line_error(err, "interrupted")
    assert "stack trace" not in err and not list(out.glob(".colmap.*"))


def test_sigterm_during_a_batch_writes_the_table_of_what_finished(tiny_pair, tmp_path, request):
    manifest = tmp_path / "pairs.json"
    rows = [{"name": f"p{i}", "ref": str(tiny_pair / "reference.mp4"), "query": str(tiny_pair / "query.mp4"),
             "aux": str(tiny_pair / "auxiliary.mp4"), "warp": "colmap", "proposals": False} for i in range(3)]
    manifest.write_text(json.dumps(rows))
    out = tmp_path / "batch"
    temp = Path(tempfile.mkdtemp(dir="/tmp"))  # short: Ray's socket paths lie under it
    request.addfinalizer(lambda: shutil.rmtree(temp, ignore_errors=True))
    proc = subprocess.Popen([sys.executable, "-m", "annotator.cli", "-q", "batch", "pair", "--manifest",
                             str(manifest), "--out", str(out), "--workers", "1"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, TMPDIR=str(temp)))
    _wait_for(lambda: (out / "p0" / "work").is_dir() or proc.poll() is not None, 180, "a pair start")
    private = [p for p in temp.iterdir() if p.name.startswith("vscd-ray-")]
    assert len(private) == 1 and stat.S_IMODE(private[0].stat().st_mode) == 0o700  # Ray's session, private
    proc.send_signal(signal.SIGTERM)
    stdout, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("interrupted"), err
    statuses = [p["status"] for p in json.loads((out / "batch.json").read_text())["pairs"]]
    assert len(statuses) == 3 and statuses[-1] == "interrupted" and set(statuses) <= {"done", "interrupted"}
    assert f"{statuses.count('interrupted')} interrupted" in stdout
    assert not any(p.name.startswith("vscd-ray-") for p in temp.iterdir())  # removed at exit


def test_ctrl_c_while_a_commands_help_loads_is_one_line(monkeypatch, capsys):
    """Ctrl-C while the parser is built or a command's help imports what it lists (``train model --help``: torch,
    seconds), made deterministic: the interrupt is raised where the help formats its choices."""
    import annotator.cli.options as options

    def interrupted(self):
        raise KeyboardInterrupt()

    monkeypatch.setattr(options.ConfNames, "_load", interrupted)
    assert cli(["train", "model", "--help"]) == 130
    _one_line_error(capsys.readouterr().err, "interrupted")


# 5. the tracebacks that were left --------------------------------------------------------------

def test_an_encoder_with_the_right_names_and_a_wrong_shape_is_refused_when_loaded(tmp_path, capsys):
    import tiny_onnx
    import torch

    from annotator.segment import load_segmenter

    model = tiny_onnx.sam1(tmp_path / "sam1")
    tiny_onnx.export(tiny_onnx.Sam1Encoder(), (torch.rand(1, 3, 512, 512),), model / "sam_encoder.onnx",
                     ["images"], ["image_embeddings"])  # names right, exported for 512² input
    with pytest.raises(InputError, match=r"encoder input 'images' has shape \[1, 3, 512, 512\], expected"):
        load_segmenter(model)
    assert cli(["-q", "eval", "segmenter", "--model", str(model), "--pairs", "1"]) == 2
    _one_line_error(capsys.readouterr().err, "sam_encoder.onnx", "expected [1,3,1024,1024]")
    pair = Path(__file__).parent.parent / "examples" / "pair_0000"
    assert cli(["-q", "pair", "--query", str(pair / "query.mp4"), "--aux", str(pair / "auxiliary.mp4"),
                "--segmenter", str(model), "--out", str(tmp_path / "run")]) == 2
    _one_line_error(capsys.readouterr().err, "sam_encoder.onnx", "has shape")
    assert not (tmp_path / "run").exists()  # refused before any work


def test_a_ray_client_address_without_ray_client_says_what_to_install(monkeypatch):
    import importlib.util

    if importlib.util.find_spec("grpc") is not None:
        pytest.skip("ray[client] is installed here")
    from annotator import batch

    with pytest.raises(InputError, match=r"pip install 'ray\[client\]'"):
        batch.start_ray("ray://127.0.0.1:10001")


def test_a_damaged_frame_in_the_frame_cache_is_decoded_again(tiny_pair, tmp_path, capsys):
    from annotator import ingest

    first = ingest.main({"stride": 1}, tiny_pair / "query.mp4", tmp_path, progress=False)
    images = [first.image(i) for i in range(len(first))]
    first.path(3).write_bytes(b"")  # emptied (a full disk, a copy broken off)
    with open(first.path(5), "r+b") as f:
        f.truncate(first.path(5).stat().st_size // 2)
    capsys.readouterr()
    again = ingest.main({"stride": 1}, tiny_pair / "query.mp4", tmp_path, progress=False)
    assert "decoding again" in capsys.readouterr().err
    assert all(np.array_equal(again.image(i), images[i]) for i in range(len(again)))


def test_truncated_training_caches_are_made_again(tiny_pair, tmp_path, capsys):
    from annotator.segment import data
    from annotator.segment import train as segment_train
    from vscd_model import data as vscd_data

    frames = segment_train._frames(tmp_path, "val", 5, 1, "default", 1, False)
    (path,) = tmp_path.glob("val_*.npz")
    path.write_bytes(path.read_bytes()[:200])
    capsys.readouterr()
    again = segment_train._frames(tmp_path, "val", 5, 1, "default", 1, False)
    assert "rendering the frames again" in capsys.readouterr().err
    assert all(np.array_equal(a.rgb, b.rgb) for a, b in zip(frames, again))
    assert data.load_frames(path)  # rewritten whole

    packed = vscd_data.pack(tiny_pair, 64, tmp_path)
    (folder,) = (tmp_path / "packed").iterdir()
    with open(folder / "query.npy", "r+b") as f:
        f.truncate(1000)
    again = vscd_data.pack(tiny_pair, 64, tmp_path)
    assert "packing it again" in capsys.readouterr().err
    assert np.array_equal(again.query, packed.query)


# 6. annotate review -----------------------------------------------------------------------------

def test_review_opens_only_a_whole_review_recording_and_says_when_no_viewer_starts(tiny_pair, tmp_path, capsys,
                                                                                   monkeypatch):
    run = tmp_path / "run"
    assert cli(_pair_args(tiny_pair, run)) == 0
    capsys.readouterr()
    rrd = run / "review.rrd"
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(rrd.read_bytes()[: rrd.stat().st_size // 2])
    text = tmp_path / "notes.rrd"
    text.write_text("not a recording")
    from annotator.label import review

    monkeypatch.setattr(review, "VIEWER_SETTINGS", tmp_path / "viewer")  # not the user's own cache
    monkeypatch.setenv("DISPLAY", ":97")  # a display that is not there: no viewer can start
    for path, needle in ((cut, "incomplete"), (text, "not a Rerun recording"),
                         (tiny_pair / "query.mp4", "not a Rerun recording")):
        assert cli(["review", str(path)]) == 2
        _one_line_error(capsys.readouterr().err, str(path), needle)
    assert cli(["review", str(run)]) == 2
    _one_line_error(capsys.readouterr().err, "did not start", f"rerun {rrd}")
    monkeypatch.delenv("DISPLAY")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert cli(["review", str(run)]) == 2
    _one_line_error(capsys.readouterr().err, "no display", "--serve-web")
    assert "opened" not in capsys.readouterr().out


# 7. security --------------------------------------------------------------------------------------

def test_the_viewer_we_start_listens_on_this_machine_only_with_analytics_off(tiny_pair, tmp_path, capsys,
                                                                               monkeypatch):
    from annotator.label import review

    run = tmp_path / "run"
    assert cli(_pair_args(tiny_pair, run)) == 0
    started = []

    class Viewer:  # stands in for the viewer process: stays up, like a viewer that opened
        def __init__(self, args, env, **kwargs):
            started.append((args, env))
            self.stderr = open(os.devnull)

        def wait(self, timeout):
            raise subprocess.TimeoutExpired("rerun", timeout)

    monkeypatch.setattr(review, "VIEWER_SETTINGS", tmp_path / "viewer")
    review._viewer_env()  # the viewer's settings made (by Rerun's own 'rerun analytics disable')
    monkeypatch.setattr(review.subprocess, "Popen", Viewer)
    monkeypatch.setenv("DISPLAY", ":0")
    assert cli(["review", str(run)]) == 0
    (args, env), = started
    assert args[args.index("--bind") + 1] == "127.0.0.1"
    config = json.loads((Path(env["XDG_CONFIG_HOME"]) / "rerun" / "analytics.json").read_text())
    assert config["analytics_enabled"] is False
    assert cli(["review", str(run), "--bind", "0.0.0.0"]) == 0  # only where the user asks for more
    assert started[1][0][started[1][0].index("--bind") + 1] == "0.0.0.0"


# 8. start-up --------------------------------------------------------------------------------------

def test_help_and_usage_errors_load_no_heavy_library():
    probe = textwrap.dedent("""
        import sys
        from annotator.cli import build_parser
        parser = build_parser()
        parser.format_help()
        for argv in (["pair", "--help"], ["pair", "--warp", "bogus"], ["synth", "--bogus"], ["train", "model"]):
            try:
                parser.parse_args(argv)
            except SystemExit:
                pass
        print(sorted(m for m in ("torch", "cv2", "onnx", "onnxruntime", "rerun", "pycolmap", "ray")
                     if m in sys.modules))
    """)
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "[]"
