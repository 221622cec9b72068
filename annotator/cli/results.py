"""``annotate --record FILE <command>`` keeps a command's figures; ``annotate results`` makes the page from them."""

from __future__ import annotations

import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path

from annotator.errors import InputError


class Capture:
    """stdout passed through, its last JSON line kept (what every eval and bench command prints last)."""

    def __init__(self, stream):
        self.stream, self.last_json, self._line = stream, None, ""

    def write(self, text: str) -> int:
        self._line += text
        *done, self._line = self._line.split("\n")
        for line in done:
            if line.startswith("{"):
                self.last_json = line
        return self.stream.write(text)

    def __getattr__(self, name):  # flush, fileno, isatty ... of the real stream
        return getattr(self.stream, name)


def check_record(path: Path) -> None:
    """Before any work: a ``.json`` path whose folder exists, and not a file other than an earlier record."""
    if path.suffix != ".json":
        raise InputError(f"{path}: a record is a .json file; name it e.g. docs/records/labels-default.json")
    if not path.parent.is_dir():
        raise InputError(f"{path.parent}: no such folder for the record; create it or record elsewhere")
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except (OSError, ValueError):
            old = None
        if not (isinstance(old, dict) and {"command", "result"} <= set(old)):
            raise InputError(f"{path}: exists and is not a record of 'annotate --record'; choose another name")


def write_record(path: Path, argv: list[str], captured: Capture) -> None:
    from annotator.io.atomic import write_json

    if captured.last_json is None:
        raise InputError(f"{path}: the command printed no JSON line, so there is nothing to record")
    command = "annotate " + shlex.join(argv)
    write_json(path, {"command": command, "date": time.strftime("%Y-%m-%d"),
                      "machine": f"{platform.machine()}, {len(os.sched_getaffinity(0))} cores, "
                                 f"Python {platform.python_version()}",
                      "result": json.loads(captured.last_json)})


def without_record(argv: list[str]) -> list[str]:
    """The command line with ``--record FILE`` (or ``--record=FILE``) taken out: the command a record names."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--record":
            skip = True
        elif not a.startswith("--record="):
            out.append(a)
    return out


def add_commands(sub) -> None:
    p = sub.add_parser("results", help="write the results page from the records of 'annotate --record'",
                       description="Render every record (*.json) in a folder as one markdown page: each record's "
                                   "command and its figures.")
    p.add_argument("--records", type=Path, default=Path("docs/records"), help="folder of records (default "
                                                                             "docs/records)")
    p.add_argument("--out", type=Path, default=Path("docs/results.md"), help="the page (default docs/results.md)")
    p.set_defaults(func=cmd_results)


def cmd_results(args) -> int:
    from annotator.bench import results

    n = results.main(args.records, args.out)
    print(f"{args.out}: {n} records", file=sys.stderr)
    return 0
