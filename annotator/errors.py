"""The project's exception types: bad input (its message is shown to the user as a single line), and SIGTERM."""

import zipfile


class InputError(Exception):
    """Bad user input (a missing or corrupt file, an unusable setting): names the input and
    what to do. The CLI prints it as ``error: <message>`` and exits with status 2."""


def warn(message: str) -> None:
    """A one-line warning on stderr (work goes on: e.g. a corrupt cache is recomputed)."""
    import sys

    print(f"warning: {message}", file=sys.stderr)


class Terminated(BaseException):
    """SIGTERM, raised where the program is, so every temporary is cleaned up as for Ctrl-C."""


CACHE_ERRORS = (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile)
"""What reading a truncated or malformed cache file raises (numpy, json, zipfile): recompute it."""
