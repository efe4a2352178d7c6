"""A test double of a policy, and a script that serves it with the real PolicyServer over Zenoh.

DummyPolicy answers actions[b, t, :] = agent_pos[b, -1, 0] + 0.01 * t, so a test can tell which
request a chunk answers. Run as a script to get a server in its own process (kill tests):
    python dummy_server.py --listen tcp/127.0.0.1:PORT [--connect ...] [--delay 0.01] [--name dummy]
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

import numpy as np

from koopmanflow.protocol import ArraySpec, PolicyMetadata, TransportSettings

S, N, T, A = 5, 16, 8, 3


class DummyPolicy:
    def __init__(self, delay_s: float = 0.0, n_obs_steps: int = 1, name: str = "dummy"):
        self.delay_s = delay_s
        self.calls: list[int] = []  # batch size of each infer call
        self._meta = PolicyMetadata(
            name=name, obs_spec={"agent_pos": ArraySpec((S,)), "point_cloud": ArraySpec((N, 3))},
            action_dim=A, horizon=T, n_obs_steps=n_obs_steps, n_action_steps=4, default_nfe=1, num_params=42,
            action_low=(-1.0,) * A, action_high=(1.0,) * A,
        )

    @property
    def metadata(self) -> PolicyMetadata:
        return self._meta

    def infer(self, obs, *, nfe=None, seeds=None):
        pos = obs["agent_pos"]
        B = pos.shape[0]
        assert obs["point_cloud"].shape == (B, self._meta.n_obs_steps, N, 3)
        if np.any(pos[:, -1, 0] == 777.0):
            raise RuntimeError("dummy failure on request")
        self.calls.append(B)
        if self.delay_s:
            time.sleep(self.delay_s)
        base = pos[:, -1, 0].astype(np.float32)
        acts = base[:, None, None] + 0.01 * np.arange(T, dtype=np.float32)[None, :, None] + np.zeros((B, T, A), np.float32)
        e = np.tile(np.arange(T, dtype=np.float32), (B, 1))
        return {"actions": acts, "energy_inv": e, "energy_var": e * 0.5 + (nfe or 1)}

    def reset(self):
        pass


def dummy_obs(value: float, n_obs_steps: int = 1) -> dict:
    return {"agent_pos": np.full((n_obs_steps, S), value, np.float32),
            "point_cloud": np.zeros((n_obs_steps, N, 3), np.float32)}


def main(argv=None) -> int:
    from koopmanflow.protocol.session import open_session
    from koopmanflow.server.policy_server import PolicyServer, ServerConfig

    ap = argparse.ArgumentParser()
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--mode", default="peer")
    ap.add_argument("--name", default="dummy")
    ap.add_argument("--delay", type=float, default=0.0)
    ap.add_argument("--max-batch", type=int, default=16)
    a = ap.parse_args(argv)
    session = open_session(TransportSettings(mode=a.mode, listen=a.listen, connect=a.connect))
    server = PolicyServer(DummyPolicy(a.delay, name=a.name), session, ServerConfig(name=a.name, max_batch=a.max_batch))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with server:
        print(f"READY {server.replica}", flush=True)
        stop.wait()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
