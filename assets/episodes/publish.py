"""Build a dataset folder out of sight and publish it in one step.

A dataset ``<root>/<name>`` is built in a hidden folder beside it (``<root>/.<name>.tmp-*/<name>``)
and swapped into place by renames only once it is complete, so a killed process never leaves a
partial dataset visible. Build folders a killed run left behind carry a recognisable name, and
the next run (holding the output folder's lock) removes them.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

BUILD_MARK = ".tmp-"  # .<name>.tmp-XXXX: a folder being built
OLD_MARK = ".old-"  # .<name>.old-PID: the previous version during the swap


class BuildFolder:
    """A hidden folder to build ``root/name`` in; ``publish()`` swaps it into place, ``remove()`` drops it."""

    def __init__(self, root: Path, name: str):
        self.final = Path(root) / name
        self.final.parent.mkdir(parents=True, exist_ok=True)
        self._parent = Path(tempfile.mkdtemp(prefix=f".{name}{BUILD_MARK}", dir=self.final.parent))
        self.path = self._parent / name

    def remove(self) -> None:
        shutil.rmtree(self._parent, ignore_errors=True)


def publish_folder(tmp: Path, final: Path) -> None:
    """Swap a finished folder into place (rename is atomic on one filesystem)."""
    old = final.with_name(f".{final.name}{OLD_MARK}{os.getpid()}")
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    if old.exists():
        shutil.rmtree(old, ignore_errors=True)


def remove_stale_builds(datasets_root: Path) -> list[str]:
    """Delete hidden build folders a killed run left behind (only safe while holding the folder's lock)."""
    removed = []
    if datasets_root.is_dir():
        for d in sorted(datasets_root.glob(f".*{BUILD_MARK}*")) + sorted(datasets_root.glob(f".*{OLD_MARK}*")):
            if d.is_dir():
                shutil.rmtree(d, ignore_errors=True)
                removed.append(d.name)
    return removed
