"""The project's data behind a URI: a local folder, or an fsspec filesystem mirrored in a local cache.

Stages write with local libraries (LeRobot, pyarrow, faiss, sqlite), so a stage never writes to an
object store directly. With a remote root (``s3://bucket/prefix``, ``file:///mnt/share``,
``memory://...``; any fsspec protocol, opened through universal-pathlib) each stage works in a local
cache folder: ``pull(rel)`` brings a file or folder of the root into the cache, ``push(rel)`` sends
it back, ``synced(rel)`` pulls before a block and pushes after it when the block succeeds. A local
root has no cache: ``local()`` is the folder itself, and pull and push do nothing.

A push uploads the files that changed, then writes the folder's manifest (every file's size and
sha256) to ``<root>/.xembody/manifests/<rel>.json``, last. A pull reads the manifests that cover
what it asks for and fetches only the files they list, each checked against its sha256, so a pull
never takes a half-pushed folder for a finished one: files uploaded but not yet listed are left
out, and a listed file overwritten by a push still in flight fails the pull with an error that says
so. Files under no manifest (a folder uploaded by other tools) are fetched as they are. Both
directions skip what is unchanged: the cache remembers each file's remote tag (ETag or mtime) and
local sha256 in ``<cache>/.xembody-sync/state.json``.
"""

from __future__ import annotations

import json
import os
import time
import uuid
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from assets.core.files import atomic_write_bytes, sha256_file

MANIFESTS = ".xembody/manifests"  # under the root; data keys never start with ".xembody"
STATE_DIR = ".xembody-sync"  # under the cache: what each cached file was when last pulled or pushed
DEFAULT_CACHE = ".xembody/cache"  # relative to the working directory
_PART = ".xembody-part"  # suffix of a download in progress


class StoreError(RuntimeError):
    """A pull found the remote copy inconsistent (a push in flight, or a file altered after its push)."""


def is_uri(root: str) -> bool:
    """True for ``protocol://...`` roots (fsspec), False for a plain local folder."""
    return "://" in str(root)


def default_cache(root: str) -> Path:
    """``.xembody/cache/<protocol>/<bucket>/<prefix>`` under the working directory."""
    proto, _, rest = str(root).partition("://")
    return Path(DEFAULT_CACHE, proto, *[p for p in rest.split("/") if p not in ("", ".", "..")]).resolve()


def _key(parts: tuple[str, ...]) -> str:
    """Parts of a path under the root as one ``a/b/c`` key; no absolute or ``..`` parts."""
    key = PurePosixPath(*[str(p).strip("/") for p in parts if str(p).strip("/")]).as_posix()
    if key in ("", "."):
        raise ValueError("pull/push need a path under the storage root (e.g. 'recordings/small'), got none")
    if ".." in key.split("/") or key.startswith(".xembody"):
        raise ValueError(f"'{key}': a storage path may not contain '..' or start with '.xembody'")
    return key


def _under(key: str, scope: str) -> bool:
    return key == scope or key.startswith(scope + "/")


def _tag(info: Mapping[str, Any]) -> str:
    """What identifies one version of a remote file: size and the backend's ETag / mtime."""
    ver = next((info[k] for k in ("ETag", "etag", "mtime", "LastModified", "created") if info.get(k)), "")
    return f"{info.get('size')}:{ver}"


DEFAULT_DATA_ROOT = "data"  # the project's data folder, relative to the working directory


@dataclass(frozen=True)
class PullResult:
    path: Path  # the local copy
    fetched: int  # files downloaded
    unchanged: int  # files already in the cache
    removed: int  # cached files no longer at the root


@dataclass(frozen=True)
class PushResult:
    path: Path  # the local copy that was pushed
    uploaded: int  # files sent
    unchanged: int  # files the root already had, byte for byte
    manifest: str  # URI of the manifest written last


@dataclass(frozen=True)
class Store:
    """``root``: a local folder or an fsspec URI; ``cache``: the local working copy of a URI root."""

    root: str = DEFAULT_DATA_ROOT
    cache: str = ""
    storage_options: Mapping[str, Any] = field(default_factory=dict)

    @property
    def remote(self) -> bool:
        return is_uri(self.root)

    # -- where things are ---------------------------------------------------------------------------
    def local(self, *parts: str) -> Path:
        """The local path of ``parts``: under the root itself when it is local, else under the cache."""
        if not self.remote:
            return Path(self.root or "data").resolve().joinpath(*parts)
        base = Path(self.cache).resolve() if self.cache else default_cache(self.root)
        return base.joinpath(*parts)

    def upath(self, *parts: str):
        """``parts`` at the root as a ``UPath`` (universal-pathlib), with the storage options."""
        from upath import UPath

        return UPath(self.root, **dict(self.storage_options)).joinpath(*parts)

    def uri(self, *parts: str) -> str:
        return str(self.upath(*parts)) if self.remote else str(self.local(*parts))

    @property
    def _fs(self):
        return self.upath().fs

    @property
    def _base(self) -> str:
        return self.upath().path.rstrip("/")

    def _rpath(self, key: str) -> str:
        return f"{self._base}/{key}"

    def _manifest_rpath(self, scope: str) -> str:
        return f"{self._base}/{MANIFESTS}/{scope}.json"

    # -- remote listing -------------------------------------------------------------------------------
    def _remote_files(self, key: str) -> dict[str, dict]:
        """{key: info} of every file at or under ``key`` (an empty dict when nothing is there)."""
        fs, rp = self._fs, self._rpath(key)
        try:
            found = fs.find(rp, detail=True)
        except FileNotFoundError:
            return {}
        base = self._base + "/"
        out = {}
        for path, info in found.items():
            path = fs._strip_protocol(path)
            k = path[len(base) :] if path.startswith(base) else path.lstrip("/")
            if info.get("type", "file") == "file" and _under(k, key) and not k.endswith(_PART):
                out[k] = info
        return out

    def _manifests(self, key: str) -> dict[str, dict[str, dict]]:
        """{scope: {key: {size, sha256}}} of the manifests covering ``key``: its ancestors', its own, its descendants'."""
        fs = self._fs
        scopes = ["/".join(key.split("/")[:i]) for i in range(1, key.count("/") + 1)] + [key]
        paths = [self._manifest_rpath(s) for s in scopes]
        desc = f"{self._base}/{MANIFESTS}/{key}/"
        try:
            paths += sorted(fs._strip_protocol(p) for p in fs.find(desc) if p.endswith(".json"))
        except FileNotFoundError:
            pass
        out = {}
        for p in paths:
            try:
                doc = json.loads(fs.cat_file(p))
            except FileNotFoundError:
                continue
            scope = doc["scope"]
            out[scope] = {f"{scope}/{k}" if k else scope: v for k, v in doc["files"].items()}
        return out

    # -- the cache's memory of what it holds -----------------------------------------------------------
    def _state_path(self) -> Path:
        return self.local(STATE_DIR, "state.json")

    def _read_state(self) -> dict[str, dict]:
        try:
            return json.loads(self._state_path().read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return {}

    def _write_state(self, key: str, records: Mapping[str, dict]) -> None:
        """Replace what the state says about the files at or under ``key`` with ``records``. Re-read first:
        another process may have written since; a record lost to a race only costs a re-download."""
        state = {k: v for k, v in self._read_state().items() if not _under(k, key)} | dict(records)
        atomic_write_bytes(self._state_path(), json.dumps(state, sort_keys=True).encode())

    def _local_sha(self, key: str, state: Mapping[str, dict]) -> str:
        p = self.local(key)
        st, rec = p.stat(), state.get(key)
        if rec and rec.get("size") == st.st_size and rec.get("mtime_ns") == st.st_mtime_ns and rec.get("sha256"):
            return rec["sha256"]
        return sha256_file(p)

    def _local_files(self, key: str) -> list[str]:
        p = self.local(key)
        if p.is_file():
            return [key]
        if not p.is_dir():
            return []
        base = self.local()
        return sorted(
            f.relative_to(base).as_posix() for f in p.rglob("*") if f.is_file() and not f.name.endswith(_PART)
        )

    # -- the two directions -----------------------------------------------------------------------------
    def pull(self, *parts: str) -> Path:
        """Bring ``parts`` (a file or a folder) from the root into the cache; returns the local path."""
        return self.pull_result(*parts).path

    def pull_result(self, *parts: str) -> PullResult:
        local = self.local(*parts)
        if not self.remote:
            return PullResult(local, 0, 0, 0)
        key = _key(parts)
        self._fs.invalidate_cache()  # another process may have pushed since this one last listed
        remote = self._remote_files(key)
        manifests = self._manifests(key)
        wanted: dict[str, str | None] = {}  # key -> expected sha256 (None: under no manifest)
        for k in remote:
            scope = max((s for s in manifests if _under(k, s)), key=len, default=None)
            if scope is None:
                wanted[k] = None
            elif k in manifests[scope]:
                wanted[k] = manifests[scope][k]["sha256"]
            # else: uploaded by a push whose manifest is not written yet, or left over: not part of the data
        for scope, files in manifests.items():
            for k in files:
                deepest = max((s for s in manifests if _under(k, s)), key=len)
                if deepest == scope and _under(k, key) and k not in remote:
                    raise StoreError(
                        f"{self.uri(k)}: listed in the manifest of '{scope}' but missing at the root "
                        "(a push in flight, or the file was deleted): pull again once the push has finished"
                    )
        state = self._read_state()
        fetch = []
        for k, sha in wanted.items():
            p, rec = self.local(k), state.get(k)
            if p.is_file() and rec and rec.get("remote") == _tag(remote[k]):
                st = p.stat()
                if rec.get("size") == st.st_size and rec.get("mtime_ns") == st.st_mtime_ns:
                    if sha is None or rec.get("sha256") == sha:
                        continue
            fetch.append(k)
        if fetch:
            parts_ = [self.local(k).with_name(f".{self.local(k).name}.{uuid.uuid4().hex[:8]}{_PART}") for k in fetch]
            for p in parts_:
                p.parent.mkdir(parents=True, exist_ok=True)
            try:
                self._fs.get([self._rpath(k) for k in fetch], [str(p) for p in parts_])
                shas = [sha256_file(part) for part in parts_]
                for k, got in zip(fetch, shas):  # all checked before any is moved in: the old copy stays whole
                    if wanted[k] is not None and got != wanted[k]:
                        raise StoreError(
                            f"{self.uri(k)}: sha256 {got[:12]} differs from its manifest's {wanted[k][:12]} "
                            "(overwritten by a push in flight?): pull again once the push has finished"
                        )
                for k, part, got in zip(fetch, parts_, shas):
                    os.replace(part, self.local(k))
                    st = self.local(k).stat()
                    state[k] = {
                        "remote": _tag(remote[k]),
                        "size": st.st_size,
                        "mtime_ns": st.st_mtime_ns,
                        "sha256": got,
                    }
            finally:
                for p in parts_:
                    p.unlink(missing_ok=True)
        removed = 0
        for k in self._local_files(key):  # the cache mirrors the root: drop what is no longer there
            if k not in wanted:
                self.local(k).unlink()
                state.pop(k, None)
                removed += 1
        if manifests and not local.exists() and not remote:
            local.mkdir(parents=True, exist_ok=True)  # a pushed empty folder
        self._write_state(key, {k: v for k, v in state.items() if k in wanted})
        return PullResult(local, len(fetch), len(wanted) - len(fetch), removed)

    def push(self, *parts: str, prune: bool = False) -> PushResult:
        """Send ``parts`` (a file or a folder) from the cache to the root; the manifest is written last.

        Only files whose sha256 differs from what the root's manifests list are uploaded. ``prune``: also
        delete files at the root under ``parts`` that the local copy no longer has (pulls ignore them).
        A local root: nothing is sent.
        """
        local = self.local(*parts)
        if not self.remote:
            return PushResult(local, 0, 0, "")
        key = _key(parts)
        if not local.exists():
            raise FileNotFoundError(f"{local}: nothing to push to {self.uri(key)} (the stage wrote nothing there)")
        fs = self._fs
        fs.invalidate_cache()
        state = self._read_state()
        files = self._local_files(key)
        entries = {k: {"size": self.local(k).stat().st_size, "sha256": self._local_sha(k, state)} for k in files}
        manifests, remote = self._manifests(key), self._remote_files(key)

        def pushed_sha(k: str) -> str | None:  # as the deepest manifest covering k lists it
            scope = max((s for s in manifests if _under(k, s)), key=len, default=None)
            return manifests[scope].get(k, {}).get("sha256") if scope else None

        upload = [k for k in files if k not in remote or pushed_sha(k) != entries[k]["sha256"]]
        if upload:
            for d in {self._rpath(k).rsplit("/", 1)[0] for k in upload}:
                fs.makedirs(d, exist_ok=True)
            fs.put([str(self.local(k)) for k in upload], [self._rpath(k) for k in upload])
        rel = {(k[len(key) + 1 :] if k != key else ""): v for k, v in entries.items()}
        doc = {"scope": key, "files": rel, "pushed_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        target = self._manifest_rpath(key)
        tmp = f"{target}.{uuid.uuid4().hex[:8]}.tmp"
        fs.makedirs(target.rsplit("/", 1)[0], exist_ok=True)
        fs.pipe_file(tmp, json.dumps(doc, indent=1, sort_keys=True).encode())
        fs.mv(tmp, target)  # S3: a server-side copy, so the manifest appears whole or not at all
        desc = f"{self._base}/{MANIFESTS}/{key}/"
        try:
            inner = [p for p in fs.find(desc) if p.endswith(".json")]
        except FileNotFoundError:
            inner = []
        if inner:  # this manifest covers theirs now
            fs.rm(inner)
        fs.invalidate_cache()
        after = self._remote_files(key)
        if prune and (stale := sorted(set(after) - set(entries))):
            fs.rm([self._rpath(k) for k in stale])
        for k in files:
            st = self.local(k).stat()
            state[k] = {
                "remote": _tag(after[k]),
                "size": st.st_size,
                "mtime_ns": st.st_mtime_ns,
                "sha256": entries[k]["sha256"],
            }
        self._write_state(key, {k: state[k] for k in files})
        return PushResult(local, len(upload), len(files) - len(upload), f"{self.upath()}/{MANIFESTS}/{key}.json")

    @contextmanager
    def synced(self, *parts: str, pull: bool = True, push: bool = True) -> Iterator[Path]:
        """Pull ``parts`` before the block, push them after it (only if the block raised nothing)."""
        path = self.pull(*parts) if pull else self.local(*parts)
        yield path
        if push:
            self.push(*parts)
