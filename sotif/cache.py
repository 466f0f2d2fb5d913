"""sotif's folder for files it can rebuild: ``$SOTIF_CACHE_DIR``, else ``$XDG_CACHE_HOME/sotif``,
else ``~/.cache/sotif``."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir(*parts: str) -> Path:
    """The cache folder, or the sub-folder ``parts`` of it (not created here)."""
    base = os.environ.get("SOTIF_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "sotif")
    return Path(base, *parts)
