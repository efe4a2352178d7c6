"""Screenshot of the live Rerun web viewer that `kf-serve --rerun serve` hosts, with a client running.

    python scripts/viewer_screenshot.py [--out docs/rerun-viewer.png] [--env dexart-bucket] [--wait 40]

Starts `kf-serve --rerun serve:PORT` on the bundled checkpoint (on dexart-bucket; for another env, or with
`--ckpt random`, a random tiny checkpoint of the env's spaces, which shows the layout, not a trained
policy's energies), runs `kf-client --image
--rerun connect:...` for an episode into the same viewer (the camera images are only logged; the
policy reads state and point cloud), opens the web viewer in headless Chromium
(Debian's `chromium`; `apt-get install chromium`), waits until the page has drawn, and saves a PNG.
Chromium is driven over its DevTools protocol with a minimal stdlib websocket client, and may resolve
no host but 127.0.0.1 (`--host-resolver-rules`), so nothing outside this machine is contacted.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
from koopmanflow.procs import stop  # noqa: E402
from koopmanflow.protocol.transport import free_port  # noqa: E402
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-default-apps", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                  "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1"]




# ------------------------------------------------------------------------------ a minimal websocket (RFC 6455)
class WebSocket:
    """Just enough of a websocket client for Chrome DevTools on loopback: text frames, masked sends."""

    def __init__(self, url: str, timeout: float = 30.0):
        assert url.startswith("ws://"), url
        hostport, _, path = url[5:].partition("/")
        host, _, port = hostport.partition(":")
        self.sock = socket.create_connection((host, int(port)), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET /{path} HTTP/1.1\r\nHost: {hostport}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                           f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            head += self.sock.recv(1)
        if b" 101 " not in head.split(b"\r\n")[0]:
            raise RuntimeError(f"websocket handshake failed: {head[:200]!r}")

    def send(self, text: str) -> None:
        data = text.encode()
        n = len(data)
        hdr = bytes([0x81]) + (bytes([0x80 | n]) if n < 126 else
                               bytes([0x80 | 126]) + struct.pack(">H", n) if n < 65536 else
                               bytes([0x80 | 127]) + struct.pack(">Q", n))
        mask = os.urandom(4)
        self.sock.sendall(hdr + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))

    def _exact(self, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            part = self.sock.recv(n - len(buf))
            if not part:
                raise ConnectionError("devtools websocket closed")
            buf += part
        return buf

    def recv(self) -> str:
        msg = b""
        while True:
            b0, b1 = self._exact(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._exact(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._exact(8))[0]
            payload = self._exact(n)
            if b0 & 0x0F in (0x1, 0x0):
                msg += payload
                if b0 & 0x80:
                    return msg.decode()

    def close(self) -> None:
        self.sock.close()


class DevTools:
    """Send a DevTools command to a page and wait for its result."""

    def __init__(self, ws_url: str):
        self.ws, self._id = WebSocket(ws_url), 0

    def call(self, method: str, **params) -> dict:
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})


# ------------------------------------------------------------------------------ the run
def start(args: list, log: Path) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(args, stdout=open(log, "w"), stderr=subprocess.STDOUT, env=env)


def wait_for(log: Path, text: str, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while text not in log.read_text():
        if proc.poll() is not None or time.monotonic() - t0 > timeout:
            raise RuntimeError(f"no {text!r} in {log}:\n{log.read_text()}")
        time.sleep(0.2)


def make_ckpt(env_id: str, out: Path) -> Path:
    from koopmanflow.envs import make_env
    from koopmanflow.policy.runtime import random_checkpoint_for_env

    env = make_env(env_id)
    try:
        return random_checkpoint_for_env(env, out, name="tiny-demo")
    finally:
        env.close()


def screenshot(url: str, out: Path, wait: float, size=(1600, 1000), chromium: str = "chromium") -> None:
    """Open url in headless Chromium, wait `wait` s for the viewer to load and draw, save a PNG."""
    exe = shutil.which(chromium)
    if exe is None:
        raise SystemExit("chromium not found: apt-get install chromium (Debian's package)")
    port = free_port()
    profile = Path(tempfile.mkdtemp(prefix="kf-chromium-"))
    proc = subprocess.Popen([exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--remote-debugging-port={port}",
                             "--remote-debugging-address=127.0.0.1", f"--window-size={size[0]},{size[1]}", url],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                pages = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2))
                page = next(p for p in pages if p.get("type") == "page")
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise RuntimeError("headless chromium did not open its DevTools port") from None
                time.sleep(0.3)
        dt = DevTools(page["webSocketDebuggerUrl"])
        dt.call("Emulation.setDeviceMetricsOverride", width=size[0], height=size[1], deviceScaleFactor=1, mobile=False)
        time.sleep(wait)
        png = base64.b64decode(dt.call("Page.captureScreenshot", format="png")["data"])
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(png)
        dt.ws.close()
    finally:
        stop(proc, 10)
        shutil.rmtree(profile, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "rerun-viewer.png"))
    ap.add_argument("--env", default="dexart-bucket")
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--max-steps", type=int, default=300, help="steps per episode (dexart-bucket's horizon: 300)")
    ap.add_argument("--wait", type=float, default=150.0, help="seconds for the viewer to load and draw (the software "
                    "rasterizer of headless Chromium is slow)")
    ap.add_argument("--ckpt", default=None, help="checkpoint to serve (default: the bundled one on dexart-bucket, "
                    "else a random tiny one; 'random': always the random tiny one)")
    a = ap.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    tmp = Path(tempfile.mkdtemp(prefix="kf-shot-"))
    if a.ckpt is None and a.env == "dexart-bucket":
        a.ckpt = str(ROOT / "checkpoints" / "dexart-bucket-small")
    ckpt = make_ckpt(a.env, tmp / "ckpt") if a.ckpt in (None, "random") else Path(a.ckpt)
    zport, gport, wport = free_port(), free_port(), free_port()
    ep = f"tcp/127.0.0.1:{zport}"
    server = start([str(BIN / "kf-serve"), "--ckpt", str(ckpt), "--listen", ep, "--threads", "1",
                    "--rerun", f"serve:{gport}", "--rerun-web-port", str(wport)], tmp / "serve.log")
    try:
        wait_for(tmp / "serve.log", "kf-serve: serving", server)
        client = start([str(BIN / "kf-client"), "--env", a.env, "--episodes", str(a.episodes), "--max-steps",
                        str(a.max_steps), "--connect", ep, "--no-progress", "--image", "--rerun",
                        f"connect:rerun+http://127.0.0.1:{gport}/proxy"], tmp / "client.log")
        if client.wait(300) != 0:
            raise RuntimeError(f"kf-client failed:\n{(tmp / 'client.log').read_text()}")
        print((tmp / "client.log").read_text().strip())
        url = f"http://127.0.0.1:{wport}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{gport}%2Fproxy"
        screenshot(url, Path(a.out), a.wait)
        print(f"wrote {a.out} ({url})")
    finally:
        stop(server, 30, signal.SIGINT)
        print((tmp / "serve.log").read_text().strip())
    shutil.rmtree(tmp, ignore_errors=True)  # kept (logs) only when something failed
    return 0


if __name__ == "__main__":
    sys.exit(main())
