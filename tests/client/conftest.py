"""Fixtures for tests with real processes on loopback: free ports, a tiny checkpoint per env, and
`procs`, which starts kf-serve / kf-router / kf-client and kills whatever is left at teardown."""

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco (importorskip does)

BIN = Path(sys.executable).parent
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "false"}


class Proc:
    """A child process whose output is collected by a thread (so it never blocks on a full pipe)."""

    def __init__(self, args: list[str]):
        self.args = args
        self.p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV)
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self):
        for line in self.p.stdout:
            self.lines.append(line)

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def wait_for(self, text: str, timeout: float = 60.0) -> None:
        t0 = time.monotonic()
        while text not in self.output:
            if self.p.poll() is not None:
                raise AssertionError(f"{self.args[0]} exited ({self.p.returncode}) before '{text}':\n{self.output}")
            if time.monotonic() - t0 > timeout:
                raise AssertionError(f"no '{text}' from {self.args} in {timeout} s:\n{self.output}")
            time.sleep(0.05)

    def wait(self, timeout: float = 120.0) -> int:
        rc = self.p.wait(timeout)
        self._t.join(5)
        return rc

    def stop(self, sig=None) -> None:
        if self.p.poll() is None:
            if sig is None:
                self.p.terminate()
            else:
                self.p.send_signal(sig)
            try:
                self.p.wait(15)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)


@pytest.fixture
def procs():
    started: list[Proc] = []

    def start(tool: str, *args: str) -> Proc:
        p = Proc([str(BIN / tool), *map(str, args)])
        started.append(p)
        return p

    yield start
    for p in reversed(started):
        p.stop()


def _ckpt_for(env_id: str, out: Path) -> Path:
    from koopmanflow.envs import make_env
    from koopmanflow.policy.runtime import random_checkpoint_for_env

    env = make_env(env_id)
    try:
        return random_checkpoint_for_env(env, out, name="tiny-test")
    finally:
        env.close()


@pytest.fixture(scope="session")
def tiny_ckpt(tmp_path_factory):
    """tiny_ckpt(env_id) -> a random tiny checkpoint matching that env's spaces (made once per env)."""
    pytest.importorskip("torch")
    made = {}

    def get(env_id: str) -> Path:
        if env_id not in made:
            made[env_id] = _ckpt_for(env_id, tmp_path_factory.mktemp("ckpt") / env_id)
        return made[env_id]

    return get
