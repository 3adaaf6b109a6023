"""The LeRobot internals the streaming writer depends on, kept in this one module.

``RobotDatasetWriter`` uses LeRobot's metadata API but skips the per-episode rewrite of
``info.json`` and ``stats.json`` that ``LeRobotDatasetMetadata.save_episode`` does. Doing that
needs two private members of ``LeRobotDatasetMetadata``:

* ``_save_episode_metadata(row)`` buffers one episode row and keeps LeRobot's chunk/file
  bookkeeping for ``meta/episodes``;
* ``_metadata_buffer`` holds the rows not yet written; an abandoned dataset empties it, or
  LeRobot would flush it on garbage collection into a folder that has already been removed.

Private members can change in any release, so they were checked against one version
(``SUPPORTED_LEROBOT``, the version pinned in pyproject.toml). ``EpisodeMetadataInternals``
refuses any other version, and its error names the version found and the one supported.
Code outside this module does not touch LeRobot's private members.
"""

from __future__ import annotations

import functools
import importlib.metadata
from typing import Any

SUPPORTED_LEROBOT = "0.6.1"
_PRIVATE_MEMBERS = ("_save_episode_metadata", "_metadata_buffer")


class LeRobotVersionError(RuntimeError):
    """The installed LeRobot is not the version whose internals this package was checked against."""


@functools.cache
def installed_lerobot_version() -> str | None:
    """Version of the installed ``lerobot`` distribution; None if it is not installed. Cached: a
    look-up scans the installed distributions (~20 ms), and the installed version does not change
    while the process runs (tests that pretend otherwise call ``cache_clear()``)."""
    try:
        return importlib.metadata.version("lerobot")
    except importlib.metadata.PackageNotFoundError:
        return None


def require_supported_lerobot() -> str:
    """Return the installed LeRobot version, or raise LeRobotVersionError if it is not the supported one."""
    found = installed_lerobot_version()
    if found != SUPPORTED_LEROBOT:
        raise LeRobotVersionError(
            f"assets/episodes/lerobot_compat.py: found lerobot {found or '(not installed)'}, but the streaming "
            f"dataset writer supports only lerobot {SUPPORTED_LEROBOT}: it uses LeRobotDatasetMetadata's private "
            f"members {', '.join(_PRIVATE_MEMBERS)}, which were checked against that version. Install "
            f"lerobot=={SUPPORTED_LEROBOT}, or check these members in the new version and update "
            f"SUPPORTED_LEROBOT; meanwhile the writer 'lerobot' (xembody ingest --writer lerobot) uses only "
            f"LeRobot's public API."
        )
    return found


class EpisodeMetadataInternals:
    """The private parts of one ``LeRobotDatasetMetadata`` that the streaming writer uses."""

    def __init__(self, meta: Any):
        require_supported_lerobot()
        missing = [m for m in _PRIVATE_MEMBERS if not hasattr(meta, m)]
        if missing:
            raise LeRobotVersionError(
                f"assets/episodes/lerobot_compat.py: {type(meta).__name__} has no {', '.join(missing)} "
                f"(lerobot {SUPPORTED_LEROBOT} has them)"
            )
        self._meta = meta

    def append_episode_row(self, row: dict) -> None:
        """Buffer one row of ``meta/episodes`` (flushed by LeRobot's buffer logic and ``finalize()``)."""
        self._meta._save_episode_metadata(row)

    def discard_buffered_rows(self) -> None:
        """Drop the rows not yet written (the dataset is being abandoned)."""
        self._meta._metadata_buffer.clear()
