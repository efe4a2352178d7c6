"""Rerun plumbing shared by kf-client and kf-serve: the ``--rerun MODE`` flag, where recordings go,
a logger thread and the default blueprint (the client's per-step logging is koopmanflow/telemetry/client.py, the
server's per-chunk logging koopmanflow/telemetry/server.py).

Modes (both commands): ``off`` (default), ``spawn`` (a local native viewer), ``serve[:PORT]`` (a gRPC
proxy + web viewer, both bound to 127.0.0.1), ``connect[:URL]`` (stream to an existing viewer or
proxy), ``save:PATH.rrd`` (write a file).

Why a logger thread: Rerun calls cost tens of microseconds each and a sink may stall (a slow
viewer); the caller (the server's inference worker, the client's control loop) only puts a record
on a bounded queue, and a record that does not fit is dropped and counted, never waited for.

rerun is imported lazily (only when a mode other than ``off`` is used): the base install of the
client has no rerun.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import re
import shutil
import socket
import subprocess
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

log = logging.getLogger("koopmanflow.rerun")

APP_ID = "koopmanflow"
TIMELINE = "step"
DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090
MODES_HELP = "off | spawn | serve[:PORT] | connect[:URL] | save:PATH.rrd"
_URL_RE = re.compile(r"^rerun(\+https?)?://[^/\s]+/proxy$")


# ---------------------------------------------------------------------------------------------- the flag
@dataclass(frozen=True)
class RerunMode:
    """A parsed ``--rerun`` value. kind: off | spawn | serve | connect | save."""

    kind: str = "off"
    port: int = DEFAULT_GRPC_PORT  # spawn / serve: the gRPC port
    url: str | None = None  # connect
    path: str | None = None  # save

    @property
    def on(self) -> bool:
        return self.kind != "off"

    @property
    def grpc_url(self) -> str:
        """Where recordings are streamed in the spawn, serve and connect modes."""
        return self.url or f"rerun+http://127.0.0.1:{self.port}/proxy"

    def __str__(self) -> str:
        return {"off": "off", "spawn": "spawn", "serve": f"serve:{self.port}", "connect": f"connect:{self.url}",
                "save": f"save:{self.path}"}[self.kind]


def parse_rerun_mode(text: str | None) -> RerunMode:
    """Parse ``--rerun``; raises ValueError saying what is accepted."""
    t = (text or "off").strip()
    kind, _, arg = t.partition(":")
    if kind in ("off", "spawn", "serve") and kind == t:
        return RerunMode(kind)
    if kind in ("serve", "spawn"):
        if not arg.isdigit() or not 0 < int(arg) < 65536:
            raise ValueError(f"--rerun {t}: the port must be an integer in 1..65535 (e.g. --rerun {kind}:9876)")
        return RerunMode(kind, port=int(arg))
    if kind == "connect":
        url = arg or f"rerun+http://127.0.0.1:{DEFAULT_GRPC_PORT}/proxy"
        if not _URL_RE.match(url):
            raise ValueError(f"--rerun connect:{arg}: expected a URL like rerun+http://127.0.0.1:9876/proxy "
                             "(scheme rerun://, rerun+http:// or rerun+https://, path /proxy)")
        return RerunMode("connect", url=url)
    if kind == "save":
        if not arg.endswith(".rrd") or arg == ".rrd":
            raise ValueError(f"--rerun {t}: expected save:PATH.rrd (a file name ending in .rrd)")
        return RerunMode("save", path=arg)
    raise ValueError(f"--rerun {t!r}: expected one of {MODES_HELP}")


# ---------------------------------------------------------------------------------------------- analytics
def disable_analytics() -> Path:
    """Make sure Rerun's usage analytics are off before rerun is imported; returns the config file.

    Rerun 0.41 reads ``$XDG_CONFIG_HOME/rerun/analytics.json`` (default ``~/.config``) and sends
    usage events unless it says ``analytics_enabled: false``; this writes that (the effect of
    ``rerun analytics disable``, without its 4 s start-up), keeping an existing id.
    """
    base = Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config")
    cfg = base / "rerun" / "analytics.json"
    data: dict[str, Any] = {}
    try:
        data = json.loads(cfg.read_text())
        if not isinstance(data, dict):
            data = {}
    except (OSError, ValueError):
        pass
    if data.get("analytics_enabled") is False and data.get("analytics_id"):
        return cfg
    share = Path(os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share")
    data.update(analytics_enabled=False, config_file_path=str(cfg),
                data_dir_path=str(data.get("data_dir_path") or share / "rerun" / "analytics"))
    data.setdefault("analytics_id", uuid.uuid4().hex)
    data.setdefault("metadata", {})
    try:
        cfg.parent.mkdir(parents=True, exist_ok=True)
        tmp = cfg.with_name(f".analytics.json.tmp-{os.getpid()}")
        tmp.write_text(json.dumps(data))
        os.replace(tmp, cfg)
    except OSError as e:
        log.warning("could not write %s to turn Rerun analytics off (%s); run `rerun analytics disable`", cfg, e)
    return cfg


def import_rerun():
    """``import rerun`` with analytics off; a clear error where rerun is not installed."""
    disable_analytics()
    try:
        import rerun as rr
    except ImportError as e:
        raise RuntimeError(f"--rerun needs rerun-sdk: pip install 'koopmanflow[viz]' ({e})") from None
    return rr


# ---------------------------------------------------------------------------------------------- logger thread
class LogWorker:
    """A bounded queue and one daemon thread that logs in bursts, off the caller's thread.

    ``submit(item)`` never blocks: when ``maxsize`` items are waiting, the item is dropped and counted.
    Every ``interval`` s the thread takes all waiting items and calls ``handler(items)`` (default: each
    item is ``(fn, args)`` and is called): one burst per interval instead of a wake-up per item keeps
    the thread off the CPU (and the GIL) while the caller serves, and lets a handler batch its Rerun
    calls (``send_columns``).
    """

    def __init__(self, name: str = "kf-rerun", maxsize: int = 4096, interval: float = 0.05,
                 handler: Callable[[list], None] | None = None):
        self._q: queue.Queue = queue.Queue(maxsize)
        self.interval = float(interval)
        self.handler = handler or self._call_each
        self.dropped = 0
        self.done = 0
        self.errors = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, *item) -> bool:
        try:
            self._q.put_nowait(item)
            return True
        except queue.Full:
            self.dropped += 1
            return False

    @staticmethod
    def _call_each(items: list) -> None:
        for fn, *args in items:
            fn(*args)

    def _drain(self) -> list:
        items = []
        while True:
            try:
                items.append(self._q.get_nowait())
            except queue.Empty:
                return items

    def _run(self) -> None:
        while True:
            stopping = self._stop.wait(self.interval)
            items = self._drain()
            if items:
                try:
                    self.handler(items)
                    self.done += len(items)
                except Exception as e:  # a logging failure must never take anything else down
                    self.errors += 1
                    if self.errors <= 3:
                        log.warning("rerun logging failed: %s: %s", type(e).__name__, e)
            if stopping and self._q.empty():
                return

    def close(self, timeout: float = 30.0) -> None:
        """Log what is queued, then stop the thread (waits at most ``timeout`` s)."""
        self._stop.set()
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.warning("rerun logger still busy after %.0f s; %d records not logged", timeout, self._q.qsize())


# ---------------------------------------------------------------------------------------------- sinks
def _port_open(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex((host, port)) == 0


def _death_signal():
    """A preexec_fn asking Linux to SIGTERM the child when this process dies (PR_SET_PDEATHSIG), so a
    crashed kf-serve leaves no viewer behind; made in the parent, so the child only calls into libc."""
    try:
        import ctypes
        import signal
        prctl = ctypes.CDLL("libc.so.6", use_errno=True).prctl
        sig = int(signal.SIGTERM)
    except (OSError, AttributeError):
        return None
    return lambda: prctl(1, sig)


def rerun_executable() -> str:
    """The viewer binary shipped in rerun-sdk (run directly: its Python wrapper does not pass signals on)."""
    if os.environ.get("RERUN_CLI_PATH"):
        return os.environ["RERUN_CLI_PATH"]
    try:
        import rerun_cli
        exe = Path(rerun_cli.__file__).parent / "rerun"
        if exe.is_file():
            return str(exe)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found is None:
        raise RuntimeError("no Rerun viewer binary found: pip install rerun-sdk (it ships one)")
    return found


def safe_file_part(text: str) -> str:
    """A recording id made safe for a file name (ids come from the wire)."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", text)[:96] or "_"


class RerunOutput:
    """Where this process's recordings go, per mode; makes one ``RecordingStream`` per recording id.

    serve: starts ``rerun --serve-web --bind 127.0.0.1`` as a child process (a gRPC proxy on PORT and
    the web viewer on ``web_port``, both on 127.0.0.1 only), stopped by :meth:`close`; recordings
    stream into it. spawn: a native viewer on 127.0.0.1:PORT (started detached if none listens
    there, and left running for the user). save: one file per recording; ``per_recording_files``
    (the server) inserts the recording id before ``.rrd``.
    """

    def __init__(self, mode: RerunMode, *, web_port: int = DEFAULT_WEB_PORT, per_recording_files: bool = False,
                 start_timeout: float = 20.0):
        if not mode.on:
            raise ValueError("RerunOutput needs a mode other than off")
        self.mode, self.web_port, self.per_recording_files = mode, int(web_port), per_recording_files
        self.start_timeout = start_timeout
        self.rr = import_rerun()
        self._viewer: subprocess.Popen | None = None
        self.files: list[str] = []

    # ------------------------------------------------------------------ start / stop
    def start(self) -> str:
        """Start what the mode hosts; returns one line saying what listens / is written where."""
        m = self.mode
        if m.kind == "serve":
            if _port_open(m.port) or _port_open(self.web_port):
                raise RuntimeError(f"--rerun serve:{m.port}: port {m.port} or web port {self.web_port} on 127.0.0.1 "
                                   "is already in use; pick others (--rerun serve:PORT, --rerun-web-port N)")
            cmd = [rerun_executable(), "--serve-web", "--bind", "127.0.0.1", "--port", str(m.port),
                   "--web-viewer-port", str(self.web_port)]
            self._viewer = self._launch(cmd, detach=False)
            try:
                self._wait_port(m.port, "the Rerun gRPC proxy", self._viewer)
                self._wait_port(self.web_port, "the Rerun web viewer", self._viewer)
            except BaseException:
                self.close()
                raise
            return (f"gRPC proxy {m.grpc_url} and web viewer {self.viewer_url()} (127.0.0.1 only; "
                    f"pid {self._viewer.pid})")
        if m.kind == "spawn":
            if not _port_open(m.port):
                cmd = [rerun_executable(), "--bind", "127.0.0.1", "--port", str(m.port), "--expect-data-soon"]
                viewer = self._launch(cmd, detach=True)  # left running for the user, like rr.spawn()
                self._wait_port(m.port, "the spawned Rerun viewer (it needs a display; use --rerun serve "
                                        "on a headless machine)", viewer)
            return f"native viewer on {m.grpc_url}"
        if m.kind == "connect":
            return f"streaming to {m.url}"
        p = Path(m.path)
        where = str(p.with_name(f"{p.stem}.<recording>{p.suffix}")) if self.per_recording_files else m.path
        return f"saving to {where}"

    def viewer_url(self) -> str:
        from urllib.parse import quote
        return f"http://127.0.0.1:{self.web_port}/?url={quote(self.mode.grpc_url, safe='')}"

    def _launch(self, cmd: list[str], detach: bool) -> subprocess.Popen:
        out = subprocess.DEVNULL
        kw: dict[str, Any] = {"start_new_session": True} if detach else {"preexec_fn": _death_signal()}
        try:
            return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=out, env=os.environ.copy(), **kw)
        except OSError as e:
            raise RuntimeError(f"could not start the Rerun viewer ({' '.join(cmd)}): {e}") from e

    def _wait_port(self, port: int, what: str, proc: subprocess.Popen) -> None:
        deadline = time.monotonic() + self.start_timeout
        while not _port_open(port):
            if proc.poll() is not None:
                raise RuntimeError(f"{what} exited ({proc.returncode}) before listening on 127.0.0.1:{port}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"{what} did not listen on 127.0.0.1:{port} within {self.start_timeout:.0f} s")
            time.sleep(0.05)

    def close(self) -> None:
        """Stop the child viewer of the serve mode (after every stream was closed)."""
        if self._viewer is not None and self._viewer.poll() is None:
            self._viewer.terminate()
            try:
                self._viewer.wait(10)
            except subprocess.TimeoutExpired:
                self._viewer.kill()
                self._viewer.wait(5)
        self._viewer = None

    # ------------------------------------------------------------------ streams
    def path_for(self, recording_id: str) -> str:
        p = Path(self.mode.path or "rerun.rrd")
        if not self.per_recording_files:
            return str(p)
        return str(p.with_name(f"{p.stem}.{safe_file_part(recording_id)}{p.suffix}"))

    def open(self, recording_id: str, blueprint=None):
        """A new RecordingStream for ``recording_id`` with this mode's sink and the default blueprint."""
        rr = self.rr
        rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
        m = self.mode
        if m.kind == "save":
            path = Path(self.path_for(recording_id))
            n = 1
            while str(path) in self.files:  # two ids that differ only in unsafe characters
                n += 1
                path = Path(self.path_for(f"{recording_id}-{n}"))
            path.parent.mkdir(parents=True, exist_ok=True)
            sink = rr.FileSink(str(path))
            self.files.append(str(path))
        else:
            sink = rr.GrpcSink(m.grpc_url)
        rec.set_sinks(sink, default_blueprint=blueprint)
        return rec

    @staticmethod
    def close_stream(rec, timeout: float = 2.0) -> bool:
        """Flush a stream (at most ``timeout`` s: an absent viewer must not hang shutdown) and close it.

        Returns False (and warns) when the data could not be delivered, e.g. no viewer at the URL.
        """
        ok = True
        try:
            rec.flush(timeout_sec=timeout)
        except Exception as e:
            ok = False
            log.warning("rerun: could not deliver recording %s: %s", rec.get_recording_id(), e)
        try:
            rec.disconnect()
        except Exception as e:
            ok = False
            log.warning("rerun: closing recording %s failed: %s", rec.get_recording_id(), e)
        return ok


def default_blueprint():
    """The first view: energy plots on top, camera and point cloud in the middle, actions and events below.

    Server and client send the same one (the viewer keeps one default per application id), so the
    camera view is always there; it stays empty when the env gives no image (kf-client --image).
    """
    import rerun.blueprint as rrb

    energy = rrb.Horizontal(rrb.TimeSeriesView(origin="/energy/v_inv", name="v_inv energy (time-invariant)"),
                            rrb.TimeSeriesView(origin="/energy/v_var", name="v_var energy (time-variant)"))
    sensors = [rrb.Spatial2DView(origin="/camera", name="camera"), rrb.Spatial3DView(origin="/world", name="point cloud")]
    bottom = rrb.Horizontal(rrb.TimeSeriesView(origin="/action", name="executed actions"),
                            rrb.TextLogView(origin="/events", name="events"), column_shares=[3, 1])
    return rrb.Blueprint(rrb.Vertical(energy, rrb.Horizontal(*sensors, column_shares=[1, 2]), bottom,
                                      row_shares=[2, 2, 1.5]),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed"))


# ---------------------------------------------------------------------------------------------- the client side
