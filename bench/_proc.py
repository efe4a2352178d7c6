"""Process plumbing the bench scripts share: a free loopback port and stopping a child for sure."""

from __future__ import annotations

import signal
import subprocess


from koopmanflow.protocol.transport import free_port  # noqa: E402,F401 (the one helper, re-exported)


def stop(proc: subprocess.Popen, timeout: float = 30.0, sig: int = signal.SIGTERM) -> None:
    """Send ``sig`` (default SIGTERM), wait up to ``timeout`` s, then kill."""
    if proc.poll() is not None:
        return
    proc.send_signal(sig)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)
