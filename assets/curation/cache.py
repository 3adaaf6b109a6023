"""Answers cached by what determines them: the episode's content, the frames shown, the prompt,
the backend and its model. A re-run of an unchanged query makes no backend call.

One sqlite file (WAL mode, one connection per thread); keys are sha256 hex digests.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import threading
from pathlib import Path


def answer_key(content_hash: str, ticks: list[int], prompt: str, backend: str, model: str, extra: str = "") -> str:
    blob = json.dumps([content_hash, [int(t) for t in ticks], prompt, backend, model, extra])
    return hashlib.sha256(blob.encode()).hexdigest()


class AnswerCache:
    """key -> (value, text). ``None`` path: an in-memory cache for one run."""

    def __init__(self, path: str | Path | None):
        self.path = str(path) if path is not None else ":memory:"
        if path is not None:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        self._lock = threading.Lock()
        self._shared = sqlite3.connect(self.path, check_same_thread=False) if path is None else None
        with self._conn() as c:
            if path is not None:
                c.execute("PRAGMA journal_mode=WAL")
            c.execute("CREATE TABLE IF NOT EXISTS answers (key TEXT PRIMARY KEY, value REAL, text TEXT)")

    def _conn(self) -> sqlite3.Connection:
        if self._shared is not None:
            return self._shared
        if getattr(self._local, "conn", None) is None:
            self._local.conn = sqlite3.connect(self.path, timeout=30)
        return self._local.conn

    def get(self, key: str) -> tuple[float, str] | None:
        with self._lock:
            row = self._conn().execute("SELECT value, text FROM answers WHERE key = ?", (key,)).fetchone()
        return (float(row[0]), str(row[1])) if row else None

    def put(self, key: str, value: float, text: str) -> None:
        with self._lock, self._conn() as c:
            c.execute("INSERT OR REPLACE INTO answers VALUES (?, ?, ?)", (key, float(value), text))

    def __len__(self) -> int:
        with self._lock:
            return int(self._conn().execute("SELECT COUNT(*) FROM answers").fetchone()[0])
