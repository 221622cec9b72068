"""The ``annotate`` command line: one subcommand per job, each with its own ``--help``.

Options are validated by argparse before any work (a bad value: usage error, exit 2). Bad input
found later ends with a one-line ``error: ...`` on stderr and exit status 2; an environment fault
(permission denied, a full disk) with one line naming the path; Ctrl-C and SIGTERM keep what was
complete, discard what was half-written, and exit 130 / 143.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import os
import signal
import sys
from pathlib import Path

from annotator.errors import InputError, Terminated
from annotator.io import atomic
from annotator.signals import COLMAP_QUIET_LOG_LEVEL


def build_parser() -> argparse.ArgumentParser:
    from annotator.cli import batch, data, label, matching, model, results, segmenter  # light: stages load in commands

    parser = argparse.ArgumentParser(prog="annotate", description=(
        "Label video scene change detection data: generate synthetic pairs with exact ground truth, "
        "ingest recordings, segment objects, train and measure the project's models."))
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    parser.add_argument("-v", "--verbose", action="store_true", help="also show COLMAP's own log lines")
    parser.add_argument("--record", type=Path, metavar="FILE",
                        help="also keep the command line and the JSON line it prints last in FILE (.json): a "
                             "record for 'annotate results'")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    groups = {name: sub.add_parser(name, help=text).add_subparsers(dest=name, required=True, metavar="WHAT")
              for name, text in (("train", "train the project's own models"),
                                 ("eval", "measure a component against exact ground truth"),
                                 ("bench", "benchmarks that print figures"))}
    label.add_commands(sub, groups["eval"], groups["bench"])
    data.add_commands(sub, groups["bench"])
    model.add_commands(sub, groups["train"], groups["eval"], groups["bench"])
    matching.add_commands(sub, groups["eval"], groups["bench"])
    segmenter.add_commands(groups["train"], groups["eval"])
    batch.add_commands(sub, groups["bench"])
    results.add_commands(sub)
    return parser


def _os_error(e: OSError) -> str:
    path = atomic.final_path(e.filename) if e.filename else "output"
    if e.errno == errno.ENOSPC:
        disk = f" ({atomic.mount_point(e.filename)})" if e.filename else ""
        need = f": {e.strerror}" if e.strerror and e.strerror != os.strerror(errno.ENOSPC) else ""
        return f"{path}: no space left on the device{disk}{need}; free some space (or write elsewhere) and rerun"
    if isinstance(e, PermissionError):
        return f"{path}: permission denied; make it readable/writable for you or choose another path"
    return f"{path}: {e.strerror or e}; check the path and rerun"


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except KeyboardInterrupt:  # Ctrl-C while a command's help loads what it lists
        print("interrupted", file=sys.stderr)
        return 130
    if not args.verbose:
        os.environ.setdefault("GLOG_minloglevel", str(COLMAP_QUIET_LOG_LEVEL))  # before pycolmap is imported
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: atomic.terminate())
    captured = None
    try:
        if args.record is not None:
            from annotator.cli import results

            results.check_record(args.record)  # before any work
            captured = results.Capture(sys.stdout)
        with contextlib.redirect_stdout(captured) if captured else contextlib.nullcontext():
            status = args.func(args)  # a handler returns 1 where some of its work failed (a batch)
        if atomic.terminated():  # the Terminated raised was swallowed (see atomic.terminate)
            raise Terminated()
        if captured is not None and not status:
            results.write_record(args.record, results.without_record(sys.argv[1:] if argv is None else argv),
                                 captured)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader of stdout went away (e.g. '| head'): nothing more to say
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as e:
        if getattr(args, "out", None) is not None:
            e = atomic.disk_full_error(e, args.out)
        print(f"error: {_os_error(e)}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, Terminated) as e:
        print("interrupted; completed results were kept, partial ones discarded", file=sys.stderr)
        return 143 if isinstance(e, Terminated) else 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    return status or 0
