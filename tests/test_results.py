"""The results page is made from what commands printed: ``annotate --record`` keeps a command and its JSON line,
``annotate results`` renders the records."""

import json
from pathlib import Path

from annotator.cli import main as cli

EXAMPLE = Path(__file__).parent.parent / "examples" / "pair_0000"
SCORE = ["score", "--labels", str(EXAMPLE), "--pred", str(EXAMPLE / "gt")]


def test_a_recorded_command_becomes_a_section_of_the_results_page(tmp_path, capsys):
    records = tmp_path / "records"
    records.mkdir()
    assert cli(["-q", "--record", str(records / "gt-against-itself.json"), *SCORE]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    record = json.loads((records / "gt-against-itself.json").read_text())
    assert record["result"] == printed and printed["overall"]["f1"] == 1.0
    assert record["command"] == "annotate -q " + " ".join(SCORE)  # the command to rerun, without --record
    assert cli(["results", "--records", str(records), "--out", str(tmp_path / "results.md")]) == 0
    page = (tmp_path / "results.md").read_text()
    assert "## gt-against-itself" in page and f"`{record['command']}`" in page
    assert "| overall.f1 | 1.0 |" in page and "| overall.pairs | 1 |" in page


def test_a_record_never_replaces_a_file_it_did_not_write(tmp_path, capsys):
    mine = tmp_path / "mine.json"
    mine.write_text('{"mine": 1}')
    assert cli(["-q", "--record", str(mine), *SCORE]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and str(mine) in err and err.count("\n") == 1
    assert mine.read_text() == '{"mine": 1}'
    assert cli(["-q", "--record", str(tmp_path / "no" / "r.json"), *SCORE]) == 2  # checked before any work
    assert "no such folder" in capsys.readouterr().err


def test_figures_are_the_scalars_down_to_three_levels_and_short_lists_of_rows():
    from annotator.bench.results import figures

    result = {"f1": 0.5, "pairs": [{"f1": 0.4}], "frames": [{"f": 1}] * 11, "ids": [1, 2],
              "overall": {"a": {"b": 1, "c": {"too": "deep"}}}, "path": "x" * 80}
    assert figures(result) == [("f1", 0.5), ("pairs.0.f1", 0.4), ("overall.a.b", 1)]
