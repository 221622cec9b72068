"""Reading and writing the project's files: recordings, label folders, atomic writes."""

import os
from pathlib import Path

USER_CACHE = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "vscd-annotator"
"""Where training and evaluation keep generated data by default (not the folder the command runs in), and the
Rerun viewer we start keeps its settings."""
