"""`xembody ui`: the Dagster UI (webserver + daemon) and the MLflow UI on the stores of the last demo.

``xembody demo`` records what it used (data folder, profile, Dagster home, MLflow store) in
``.xembody/last_demo.json`` beside its data folder. ``xembody ui`` reads that record, so both UIs
open on the stores the demo just wrote whatever the shell exports, and runs ``dagster dev`` and
``mlflow ui`` on 127.0.0.1, each in a process group of its own: Ctrl-C or SIGTERM stops both
groups (SIGTERM, a grace period, then SIGKILL), and every process they started goes with them.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

from assets.core.files import atomic_write_bytes
from assets.core.store import DEFAULT_DATA_ROOT
from assets.generator.profiles import DEFAULT_PROFILE
from sim_eval.robots.registry import ROBOTS_ENV

HOST = "127.0.0.1"
DAGSTER_PORT = 3000
MLFLOW_PORT = 5000
LAST_DEMO = "last_demo.json"
REPO = Path(__file__).resolve().parents[2]


def state_dir(data: str | Path) -> Path:
    """``.xembody`` beside the data folder: the demo's Dagster home, its record and the UI logs."""
    return Path(data).resolve().parent / ".xembody"


def last_demo_path(data: str | Path) -> Path:
    return state_dir(data) / LAST_DEMO


@dataclass(frozen=True)
class DemoRecord:
    """What one ``xembody demo`` used: absolute paths, so the UIs find the stores from any folder."""

    data: str
    profile: str
    dagster_home: str
    mlflow: str
    robots_files: tuple[str, ...] = ()  # robots YAML files the demo registered ($XEMBODY_ROBOTS)
    status: str = "running"  # running, then ok or failed
    started: str = ""
    finished: str = ""
    runs: dict[str, str] = field(default_factory=dict)  # run label -> Dagster run id


def write_record(rec: DemoRecord) -> Path:
    """Write the record to ``last_demo_path(rec.data)`` atomically (readers see the old or the new file)."""
    path = last_demo_path(rec.data)
    atomic_write_bytes(path, (json.dumps(asdict(rec), indent=1) + "\n").encode())
    return path


def read_record(data: str | Path) -> DemoRecord | None:
    """The record of the last demo on ``data``, or None if no demo has written one.

    Raises:
        ValueError: the file exists but is not a record (names the file and what is wrong).
    """
    path = last_demo_path(data)
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
        return DemoRecord(**{**doc, "robots_files": tuple(doc.get("robots_files", ()))})
    except (json.JSONDecodeError, TypeError) as e:
        raise ValueError(f"{path}: not a demo record ({e}); delete it or pass --profile and --dagster-home") from e


@dataclass(frozen=True)
class UiSettings:
    """The stores both UIs open, and where each value came from (flag, last demo, $VAR, default)."""

    data: Path
    profile: str
    dagster_home: Path
    mlflow: Path
    robots_files: tuple[str, ...]
    record: Path | None
    sources: dict[str, str]

    def env(self, base: Mapping[str, str]) -> dict[str, str]:
        """``base`` plus the variables the code location reads (pipelines/definitions.py binds them as EnvVar)."""
        env = {
            **base,
            "DAGSTER_HOME": str(self.dagster_home),
            "XEMBODY_DATA": str(self.data),
            "XEMBODY_PROFILE": self.profile,
            "XEMBODY_MLFLOW": str(self.mlflow),
        }
        if self.robots_files:
            env[ROBOTS_ENV] = os.pathsep.join(self.robots_files)
        return env


def resolve_settings(
    data: str | None = None,
    profile: str | None = None,
    dagster_home: str | None = None,
    env: Mapping[str, str] | None = None,
) -> UiSettings:
    """Flags first, then the last demo's record on the data folder, then the environment, then defaults.

    The data folder is the flag, else ``$XEMBODY_DATA``, else ``./data``; its record decides the
    rest, so an exported ``XEMBODY_PROFILE`` cannot point the UI at a profile the demo did not build.
    """
    env = os.environ if env is None else env
    sources = {}
    if data:
        sources["data"] = "--data"
    elif env.get("XEMBODY_DATA"):
        data, sources["data"] = env["XEMBODY_DATA"], "$XEMBODY_DATA"
    else:
        data, sources["data"] = DEFAULT_DATA_ROOT, "default"
    root = Path(data).resolve()
    rec = read_record(root)

    def pick(name: str, flag: str | None, recorded: str | None, var: str | None, default: str) -> str:
        for value, source in ((flag, f"--{name.replace('_', '-')}"), (recorded, "last demo")):
            if value:
                sources[name] = source
                return value
        if var and env.get(var):
            sources[name] = f"${var}"
            return env[var]
        sources[name] = "default"
        return default

    rec_get = (lambda k: getattr(rec, k)) if rec else (lambda k: None)
    prof = pick("profile", profile, rec_get("profile"), "XEMBODY_PROFILE", DEFAULT_PROFILE)
    home = pick("dagster_home", dagster_home, rec_get("dagster_home"), "DAGSTER_HOME", str(state_dir(root) / "dagster"))
    mlflow = pick("mlflow", None, rec_get("mlflow"), "XEMBODY_MLFLOW", str(root / "mlflow"))
    # The demo's robots files, and any this command adds (--robots, $XEMBODY_ROBOTS).
    extra = tuple(filter(None, env.get(ROBOTS_ENV, "").split(os.pathsep)))
    robots = tuple(dict.fromkeys((*(rec.robots_files if rec else ()), *extra)))
    return UiSettings(
        data=root,
        profile=prof,
        dagster_home=Path(home).resolve(),
        mlflow=Path(mlflow).resolve(),
        robots_files=tuple(robots),
        record=last_demo_path(root) if rec else None,
        sources=sources,
    )


def find_workspace(start: Path | None = None) -> Path:
    """The project's ``workspace.yaml``: in the working folder or a parent, else beside the package.

    Raises:
        FileNotFoundError: none of those holds a workspace that loads ``pipelines.definitions``.
    """
    start = Path.cwd() if start is None else Path(start)
    candidates = [d / "workspace.yaml" for d in (start.resolve(), *start.resolve().parents)] + [REPO / "workspace.yaml"]
    for c in candidates:
        if c.is_file() and "pipelines.definitions" in c.read_text():
            return c
    raise FileNotFoundError(f"no workspace.yaml loading pipelines.definitions in {start} or its parents, nor in {REPO}")


def _exe(name: str) -> str:
    """The console script ``name`` of this interpreter's environment (what ``uv run name`` runs)."""
    beside = Path(sys.executable).parent / name
    found = str(beside) if beside.is_file() else shutil.which(name)
    if not found:
        raise FileNotFoundError(f"'{name}' is not installed in {Path(sys.executable).parent} nor on PATH")
    return found


def dagster_command(port: int, workspace: Path) -> list[str]:
    return [_exe("dagster"), "dev", "-h", HOST, "-p", str(port), "-w", str(workspace)]


def mlflow_command(tracking_root: Path, port: int) -> list[str]:
    from models.experiment.tracking import TrackingConfig

    cfg = TrackingConfig(Path(tracking_root))
    return [
        _exe("mlflow"),
        "ui",
        "--backend-store-uri",
        cfg.tracking_uri,
        "--default-artifact-root",
        cfg.artifact_root,
        "-h",
        HOST,
        "-p",
        str(port),
        "--workers",
        "1",  # one person's local UI; each worker imports all of MLflow
    ]


def shell_commands(s: UiSettings, port: int = DAGSTER_PORT, mlflow_port: int = MLFLOW_PORT) -> list[str]:
    """The two commands ``xembody ui`` runs, as a person would type them from the repository root."""
    from models.experiment.tracking import TrackingConfig

    cfg = TrackingConfig(s.mlflow)
    env = f"DAGSTER_HOME={s.dagster_home} XEMBODY_DATA={s.data} XEMBODY_PROFILE={s.profile} XEMBODY_MLFLOW={s.mlflow}"
    return [
        f"{env} uv run dagster dev -h {HOST} -p {port} -w workspace.yaml",
        f"uv run mlflow ui --backend-store-uri {cfg.tracking_uri} --default-artifact-root {cfg.artifact_root} "
        f"-h {HOST} -p {mlflow_port}",
    ]


def _post_json(url: str, doc: dict, timeout: float = 3.0) -> dict:
    req = urllib.request.Request(url, data=json.dumps(doc).encode(), headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=timeout) as r:
        return json.loads(r.read())


def dagster_answers(port: int) -> bool:
    """The webserver answers GraphQL (``{ version }``)."""
    try:
        return bool(_post_json(f"http://{HOST}:{port}/graphql", {"query": "{ version }"})["data"]["version"])
    except (OSError, KeyError, TypeError, ValueError):
        return False


def mlflow_answers(port: int) -> bool:
    """The MLflow server answers ``/health``."""
    try:
        with urllib.request.urlopen(f"http://{HOST}:{port}/health", timeout=3.0) as r:
            return r.status == 200
    except (OSError, ValueError):
        return False


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_in_use(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex((HOST, port)) == 0


# --- processes -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Proc:
    pid: int
    ppid: int
    pgid: int
    state: str  # Z: exited, not yet reaped
    start: int  # clock ticks after boot: tells a pid apart from a later process with the same pid


def proc_table() -> dict[int, Proc]:
    """Every process the kernel lists in /proc (Linux); empty elsewhere."""
    out = {}
    for d in Path("/proc").glob("[0-9]*"):
        try:
            raw = (d / "stat").read_text()
        except OSError:
            continue
        # pid (comm) state ppid pgrp ...: comm may hold spaces and parentheses, so split after the last ')'
        rest = raw[raw.rfind(")") + 2 :].split()
        out[int(d.name)] = Proc(int(d.name), int(rest[1]), int(rest[2]), rest[0], int(rest[19]))
    return out


def descendants(pid: int, table: dict[int, Proc] | None = None) -> list[Proc]:
    """The living (not zombie) processes below ``pid``."""
    table = proc_table() if table is None else table
    children: dict[int, list[Proc]] = {}
    for p in table.values():
        children.setdefault(p.ppid, []).append(p)
    out, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c.pid)
    return [p for p in out if p.state != "Z"]


def alive(procs: Iterable[Proc], table: dict[int, Proc] | None = None) -> list[Proc]:
    """Those of ``procs`` that still run (same pid and start time, not a zombie)."""
    table = proc_table() if table is None else table
    return [p for p in procs if (q := table.get(p.pid)) is not None and q.start == p.start and q.state != "Z"]


def processes_with_env(name: str, value: str) -> list[Proc]:
    """The living processes whose environment holds ``name=value`` (every process a marked parent started)."""
    needle = f"{name}={value}".encode()
    out = []
    for p in proc_table().values():
        try:
            env = Path(f"/proc/{p.pid}/environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if needle in env and p.state != "Z":
            out.append(p)
    return out


def group_alive(pgid: int) -> bool:
    """Whether any live (not zombie) process is left in process group ``pgid``."""
    table = proc_table()
    if table:
        return any(p.pgid == pgid and p.state != "Z" for p in table.values())
    try:
        os.killpg(pgid, 0)
        return True
    except ProcessLookupError:
        return False


def _killpg(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def kill_now(procs: Iterable[Proc]) -> None:
    """SIGKILL each process and its process group at once (those already gone are skipped): the last
    resort that leaves nothing behind, whatever state the processes are in."""
    for p in procs:
        for kill, target in ((os.killpg, p.pgid), (os.kill, p.pid)):
            try:
                kill(target, signal.SIGKILL)
            except OSError:
                pass


def stop_groups(procs: list[subprocess.Popen], timeout_s: float = 20.0) -> None:
    """SIGTERM each child's process group, wait up to ``timeout_s`` for all of them, then SIGKILL what is left.

    Each child must lead its own group (``start_new_session=True``). Processes below a child that
    left its group (a daemon of its own) are remembered first and killed if they outlive it.
    """
    below = [p for proc in procs for p in descendants(proc.pid)]
    for proc in procs:
        _killpg(proc.pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for proc in procs:
            proc.poll()  # reap the leader, or it stays a zombie in its group
        if not any(group_alive(proc.pid) for proc in procs) and not alive(below):
            break
        time.sleep(0.2)
    for proc in procs:
        _killpg(proc.pid, signal.SIGKILL)
    for p in alive(below):
        try:
            os.kill(p.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
    for proc in procs:
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pass


@dataclass
class Service:
    name: str
    cmd: list[str]
    url: str
    answers: Callable[[], bool]
    log: Path | None
    env: dict[str, str] = field(default_factory=dict)  # on top of the shared environment
    proc: subprocess.Popen | None = None
    ready: bool = False

    def start(self, cwd: Path, env: Mapping[str, str]) -> None:
        with open(self.log, "w") if self.log else contextlib.nullcontext() as sink:  # the child keeps its copy
            self.proc = subprocess.Popen(
                self.cmd,
                cwd=cwd,
                env={**env, **self.env},
                stdin=subprocess.DEVNULL,
                stdout=sink,
                stderr=subprocess.STDOUT if self.log else None,
                start_new_session=True,  # a group of its own: the terminal's Ctrl-C reaches us, we stop it
            )

    def tail(self, n: int = 15) -> str:
        if not self.log or not self.log.is_file():
            return ""
        return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])


def serve(
    s: UiSettings,
    port: int = DAGSTER_PORT,
    mlflow_port: int = MLFLOW_PORT,
    workspace: Path | None = None,
    logs: Path | None = None,
    startup_timeout_s: float = 300.0,
    stop_timeout_s: float = 20.0,
    echo: Callable[[str], None] = lambda m: print(m, flush=True),
) -> int:
    """Run both UIs until Ctrl-C or SIGTERM; 0 after a requested stop, 1 if one died or never answered.

    Args:
        s: the stores (``resolve_settings``).
        port / mlflow_port: the Dagster and MLflow ports on 127.0.0.1.
        workspace: the workspace.yaml (default ``find_workspace()``); ``dagster dev`` runs in its folder.
        logs: folder for ``dagster.log`` and ``mlflow.log``; None: the children write to this console.
        startup_timeout_s: how long both may take to answer HTTP.
        stop_timeout_s: grace period between SIGTERM and SIGKILL.

    Raises:
        ValueError: a port is already in use.
    """
    workspace = find_workspace() if workspace is None else Path(workspace).resolve()
    for name, p in (("--port", port), ("--mlflow-port", mlflow_port)):
        if port_in_use(p):
            raise ValueError(f"{name}: port {p} on {HOST} is already in use; pass another one")
    if port == mlflow_port:
        raise ValueError(f"--port and --mlflow-port are both {port}; they must differ")
    s.dagster_home.mkdir(parents=True, exist_ok=True)
    (s.mlflow / "artifacts").mkdir(parents=True, exist_ok=True)  # sqlite needs the folder; MLflow makes the file
    if logs is not None:
        logs.mkdir(parents=True, exist_ok=True)
    services = [
        Service(
            "dagster dev",
            dagster_command(port, workspace),
            f"http://{HOST}:{port}",
            lambda: dagster_answers(port),
            logs / "dagster.log" if logs else None,
        ),
        Service(
            "mlflow ui",
            mlflow_command(s.mlflow, mlflow_port),
            f"http://{HOST}:{mlflow_port}",
            lambda: mlflow_answers(mlflow_port),
            logs / "mlflow.log" if logs else None,
            # MLflow's job runner serves GenAI jobs (scorers, prompt optimisation) this project never submits;
            # it would start a process pool beside the server.
            {"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": os.environ.get("MLFLOW_SERVER_ENABLE_JOB_EXECUTION", "false")},
        ),
    ]
    src = s.sources
    echo(
        f"xembody ui: profile '{s.profile}' ({src['profile']}), data {s.data} ({src['data']}), "
        f"Dagster home {s.dagster_home} ({src['dagster_home']}), MLflow store {s.mlflow} ({src['mlflow']})"
    )
    if s.record is None:
        echo(f"  no demo record at {last_demo_path(s.data)}: run `xembody demo` first, or pass --profile")
    stop = threading.Event()
    got: list[int] = []

    def on_signal(signum, _frame) -> None:
        got.append(signum)
        stop.set()

    # Installed before the children start: a handled signal reverts to the default in a child, an ignored
    # one (a shell's `&` ignores SIGINT) stays ignored, and `dagster dev` then ignores SIGTERM as well.
    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        env = s.env(os.environ)
        for svc in services:
            svc.start(workspace.parent, env)
        if logs:
            echo(f"  logs: {', '.join(str(svc.log) for svc in services)}")
        t0 = time.monotonic()
        deadline = t0 + startup_timeout_s
        announced = False
        while not stop.is_set():
            for svc in services:
                if svc.proc.poll() is not None:
                    when = "" if announced else " early"
                    echo(f"xembody ui: {svc.name} exited{when} with code {svc.proc.returncode}; stopping the other")
                    if svc.tail():
                        echo(svc.tail())
                    return 1
            if not announced:
                for svc in services:
                    svc.ready = svc.ready or svc.answers()
                if all(svc.ready for svc in services):
                    echo(f"  Dagster UI: {services[0].url}   (webserver + daemon, workspace {workspace})")
                    echo(f"  MLflow UI:  {services[1].url}")
                    echo(f"  Both answered after {time.monotonic() - t0:.0f}s. Ctrl-C stops both.")
                    announced = True
                elif time.monotonic() > deadline:
                    late = [svc.name for svc in services if not svc.ready]
                    echo(f"xembody ui: {', '.join(late)} did not answer within {startup_timeout_s:.0f}s; stopping")
                    return 1
            stop.wait(0.5)
        echo(f"xembody ui: {signal.Signals(got[0]).name} received, stopping both")
        return 0
    finally:
        stop_groups([svc.proc for svc in services if svc.proc is not None], stop_timeout_s)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if any(svc.proc is not None for svc in services):
            echo("xembody ui: stopped")
