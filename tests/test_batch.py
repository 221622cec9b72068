"""``annotate batch``: the manifest is checked whole before any work; every pair run on (local) Ray
equals the single-pair run; a failing pair is isolated; a rerun after a killed run completes the
set and skips the finished pairs."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from annotator.cli import main as cli
from annotator.cli.batch import read_manifest
from annotator.errors import InputError

ray = pytest.importorskip("ray")

EXAMPLE = Path(__file__).parent.parent / "examples" / "pair_0000"
ROW = {"ref": str(EXAMPLE / "reference.mp4"), "query": str(EXAMPLE / "query.mp4"),
       "aux": str(EXAMPLE / "auxiliary.mp4"), "prompts": str(EXAMPLE / "prompts.json"), "warp": "homography",
       "intrinsics": [277.128, 277.128, 159.5, 119.5], "proposals": False}


def _manifest(tmp_path: Path, rows: list[dict], name: str = "manifest.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(rows))
    return path


@pytest.mark.parametrize("row, message", [
    ({**ROW, "colour": "red"}, "unknown field 'colour'"),
    ({k: v for k, v in ROW.items() if k != "aux"}, "no 'aux'"),
    ({**ROW, "intrinsics": "1,2,3"}, "intrinsics: expected four finite numbers"),
    ({**ROW, "query": "nowhere.mp4"}, "query"),
    ({**ROW, "warp": "affine"}, "warp 'affine'"),
    ({**ROW, "name": "../up"}, "name: expected one plain folder name"),
    ({**ROW, "stride": 2, "keyframes": 5}, "stride or keyframes, not both"),
    ({**ROW, "proposals": "maybe"}, "proposals: expected true or false"),
    ({**ROW, "proposals_model": "nowhere"}, "proposals_model: "),
])
def test_a_bad_manifest_row_is_named_before_any_work(tmp_path, row, message):
    with pytest.raises(InputError, match="row 1") as e:
        read_manifest(_manifest(tmp_path, [row]))
    assert message in str(e.value)


def test_a_rows_proposals_model_reaches_its_job(tmp_path):
    rows = [{**ROW, "name": "a"}, {**ROW, "name": "b", "proposals_model": "bundled-real"}]
    jobs = read_manifest(_manifest(tmp_path, rows))
    assert [jobs[n].conf["proposals"]["model"] for n in ("a", "b")] == ["bundled", "bundled-real"]
    assert jobs["a"].key() != jobs["b"].key()  # another model: another run, not the cached one


def test_names_must_be_unique_and_csv_paths_are_relative_to_the_manifest(tmp_path):
    with pytest.raises(InputError, match="used twice"):
        read_manifest(_manifest(tmp_path, [{**ROW, "name": "a"}, {**ROW, "name": "a"}]))
    (tmp_path / "data").symlink_to(EXAMPLE)
    csv = tmp_path / "pairs.csv"
    csv.write_text("name,ref,query,aux,intrinsics,stride,proposals,warp\n"
                   'office,data/reference.mp4,data/query.mp4,data/auxiliary.mp4,"277,277,159.5,119.5",3,false,'
                   'homography\n')
    (job,) = read_manifest(csv).values()
    inputs = job.inputs
    assert inputs.query == tmp_path / "data" / "query.mp4" and inputs.reference == tmp_path / "data" / "reference.mp4"
    assert inputs.intrinsics == [277.0, 277.0, 159.5, 119.5] and inputs.query_sampling == {"stride": 3}
    assert inputs.proposals is False
    assert job.conf["union"]["warp"] == "homography"  # a row's option, in the stage conf it belongs to


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR")
    yield
    ray.shutdown()


def test_batch_equals_the_single_pair_run_and_isolates_a_failing_pair(tmp_path, local_ray, capsys):
    broken = {**ROW, "name": "broken", "query": str(EXAMPLE / "meta.json")}  # not a video
    manifest = _manifest(tmp_path, [{**ROW, "name": "ex"}, broken])
    out = tmp_path / "batch"
    assert cli(["-q", "batch", "pair", "--manifest", str(manifest), "--out", str(out), "--workers", "2"]) == 1
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    status = {p["name"]: p for p in result["pairs"]}
    assert status["ex"]["status"] == "done" and status["broken"]["status"] == "failed"
    assert "meta.json" in status["broken"]["error"] and not (out / "broken" / "labels").exists()

    single = tmp_path / "single"
    assert cli(["-q", "pair", "--ref", ROW["ref"], "--query", ROW["query"], "--aux", ROW["aux"], "--prompts",
                ROW["prompts"], "--warp", "homography", "--intrinsics", "277.128,277.128,159.5,119.5",
                "--no-proposals", "--out", str(single)]) == 0
    capsys.readouterr()
    written = sorted(p.relative_to(single / "labels") for p in (single / "labels").rglob("*") if p.is_file())
    assert written == sorted(p.relative_to(out / "ex" / "labels") for p in (out / "ex" / "labels").rglob("*")
                             if p.is_file())
    for rel in written:
        assert (single / "labels" / rel).read_bytes() == (out / "ex" / "labels" / rel).read_bytes(), rel

    assert cli(["-q", "batch", "score", "--labels", str(out), "--workers", "2", "--json"]) == 2  # recordings elsewhere
    assert "--recordings" in capsys.readouterr().err
    assert cli(["-q", "batch", "score", "--labels", str(out), "--workers", "2", "--recordings", str(EXAMPLE),
                "--json"]) == 0
    scored = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [Path(p["labels"]).parent.name for p in scored["pairs"]] == ["ex"]
    assert scored["unlabelled_pairs"] == ["broken"]
    assert cli(["-q", "score", "--labels", str(out / "ex" / "labels"), "--model", "bundled", "--ref", ROW["ref"],
                "--query", ROW["query"], "--json"]) == 0
    alone = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert scored["overall"]["f1"] == pytest.approx(alone["overall"]["f1"])
    assert scored["strata"] and scored["pairs"][0]["video_length"] == 66


def test_a_rerun_after_a_killed_run_completes_the_set(tmp_path):
    manifest = _manifest(tmp_path, [{**ROW, "name": "first"}, {**ROW, "name": "second"}])
    out = tmp_path / "batch"
    cmd = [sys.executable, "-m", "annotator.cli", "-q", "batch", "pair", "--manifest", str(manifest), "--out",
           str(out), "--workers", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 300
    while not (out / "first" / "summary.json").exists() and time.time() < deadline:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)  # the driver and its Ray workers, in the middle of the second pair
    proc.wait()
    assert (out / "first" / "summary.json").exists() and not (out / "second" / "summary.json").exists()
    first = (out / "first" / "summary.json").stat().st_mtime_ns

    done = subprocess.run(cmd[:3] + cmd[4:], capture_output=True, text=True)  # without -q: the progress bar
    assert done.returncode == 0, done.stderr[-2000:]
    status = {p["name"]: p["status"] for p in json.loads(done.stdout.strip().splitlines()[-1])["pairs"]}
    assert status == {"first": "skipped", "second": "done"}
    assert (out / "first" / "summary.json").stat().st_mtime_ns == first
    assert "label pairs" in done.stderr
    assert (out / "first" / "labels" / "labels.json").read_bytes() == \
        (out / "second" / "labels" / "labels.json").read_bytes()


def test_batch_synth_makes_the_pairs_synth_makes(tmp_path, local_ray):
    from annotator import batch
    from annotator.synth import generate

    conf = generate.make_conf("default", frames=[10, 12], size=[96, 72], changes=[1, 2])
    outcomes = batch.synth(conf, tmp_path / "batch", pairs=2, seed=4, workers=2, progress=False)
    assert [o.status for o in outcomes] == ["done", "done"]
    generate.main(conf, tmp_path / "seq", pairs=2, seed=4, progress=False)
    for pair in ("pair_0000", "pair_0001"):
        files = sorted(p.relative_to(tmp_path / "seq" / pair) for p in (tmp_path / "seq" / pair).rglob("*.png"))
        assert files and files == sorted(p.relative_to(tmp_path / "batch" / pair)
                                         for p in (tmp_path / "batch" / pair).rglob("*.png"))
        assert all((tmp_path / "seq" / pair / f).read_bytes() == (tmp_path / "batch" / pair / f).read_bytes()
                   for f in files)


def test_ray_is_imported_only_by_the_batch_commands(monkeypatch):
    probe = ("import sys\nfrom annotator.cli import build_parser\nbuild_parser()\n"
             "import pipelines.pair.pipeline, annotator.label.proposals\nprint('ray' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True).stdout.strip() == "False"

    from annotator import batch

    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    with pytest.raises(InputError, match="pip install"):
        batch.start_ray(None)
