"""`PolicyClient`: finds a served policy on Zenoh, checks it, and asks its replicas for chunks.

Connect = open a session, ask ``<prefix>/<policy>/meta`` (every replica answers with its Meta;
versions and specs are checked), subscribe to the liveliness tokens ``.../alive/*``. ``act`` sends
each request to ONE live replica through a reusable querier (so it runs once); on a timeout or an
`overloaded` refusal it retries on another live replica. Other refusals (bad_shape, ...) are the
caller's bug and raise at once.

Waiting for the reply: by default the calling thread blocks in Zenoh's reply channel. With
``busy_poll=True`` it polls the channel and yields the CPU between polls (``os.sched_yield``) instead
of sleeping, so the reply does not wait for a sleeping thread to be woken: measured on the 2-core
dev VM, the round trip minus the model's time fell from 1.8 to 1.35 ms p50 (bench/serving.py has
both). The price is a CPU core kept busy while a chunk is in flight: opt in where a core is spare.
"""

from __future__ import annotations

import itertools
import logging
import os
import threading
import time
from typing import Mapping

import numpy as np
import zenoh

from koopmanflow.protocol import (OVERLOADED, STALE_OBS, TOO_LARGE, ActReply, ActRequest, ErrorReply, Meta, PolicyKeys, PolicyMetadata,
                                  ProtocolError, TransportSettings, decode_meta, decode_reply, decode_stats, encode,
                                  parse_policy_key)

from .chunk import Chunk, HandshakeError, PolicyError, PolicyTimeout
from koopmanflow.protocol.session import open_session

log = logging.getLogger("koopmanflow.client")


def _get_all(session: zenoh.Session, key: str, timeout: float) -> list[bytes]:
    """All ok payloads of a get on key (no consolidation: one reply per replica)."""
    out = []
    for r in session.get(key, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE):
        if r.ok is not None:
            out.append(r.ok.payload.to_bytes())
    return out


def discover_policies(session: zenoh.Session, prefix: str = "kf", timeout: float = 1.0) -> dict[str, list[Meta]]:
    """{policy key chunk: [Meta of each replica]} of everything served under prefix."""
    found: dict[str, list[Meta]] = {}
    for r in session.get(f"{prefix}/*/meta", timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE):
        if r.ok is None:
            continue
        name = str(r.ok.key_expr).split("/")[-2]
        try:
            found.setdefault(name, []).append(decode_meta(r.ok.payload.to_bytes()))
        except ProtocolError as e:
            log.warning("ignoring policy %s: %s", name, e)
    return found


class PolicyClient:
    """A connection to one served policy (any number of replicas). Thread-safe ``act``."""

    def __init__(self, session: zenoh.Session, keys: PolicyKeys, metas: dict[str, Meta], *,
                 timeout: float = 1.0, retries: int = 1, pin_replica: str | None = None, owns_session: bool = True,
                 busy_poll: bool = False, max_obs_age_ms: float | None = None):
        if timeout <= 0:
            raise ValueError(f"timeout must be > 0 s, got {timeout}")
        if max_obs_age_ms is not None and not max_obs_age_ms > 0:
            raise ValueError(f"max_obs_age_ms must be > 0, got {max_obs_age_ms}")
        self.session, self.keys, self.timeout, self.retries = session, keys, float(timeout), int(retries)
        self.busy_poll = bool(busy_poll)
        self.max_obs_age_ms = max_obs_age_ms
        self._owns = owns_session
        self._metas = dict(metas)
        self.meta: Meta = next(iter(metas.values()))
        self.pin_replica = pin_replica
        self._ids = itertools.count(1)
        self._lock = threading.Condition()
        self._live: set[str] = set()
        self._queriers: dict[str, zenoh.Querier] = {}
        self._current: str | None = pin_replica
        self.counters = {"requests": 0, "retries": 0, "failovers": 0, "timeouts": 0, "stale": 0}
        self._alive_sub = session.liveliness().declare_subscriber(keys.alive_any, self._on_alive, history=True)
        with self._lock:  # history=True delivers the present tokens; give them a moment
            self._lock.wait_for(lambda: bool(self._live), timeout=min(1.0, self.timeout))

    # ------------------------------------------------------------------ connect
    @classmethod
    def connect(cls, key: str | None = None, *, settings: TransportSettings | None = None,
                session: zenoh.Session | None = None, prefix: str = "kf", timeout: float = 1.0, retries: int = 1,
                connect_timeout: float = 10.0, busy_poll: bool = False,
                max_obs_age_ms: float | None = None) -> "PolicyClient":
        """Open (or reuse) a session and handshake with the policy at ``key``.

        key: '<prefix>/<policy>', '<prefix>/<policy>/act/<replica>' (pins one replica) or None
        (the single policy served under ``prefix``). Waits up to ``connect_timeout`` s for a server.
        """
        owns = session is None
        if session is None:
            session = open_session(settings or TransportSettings(connect=["tcp/127.0.0.1:7447"], listen=[]))
        try:
            keys, pin = (parse_policy_key(key) if key else (None, None))
            deadline = time.monotonic() + connect_timeout
            while True:
                name, metas = cls._handshake(session, keys, prefix)
                if metas:
                    break
                if time.monotonic() > deadline:
                    where = keys.meta if keys else f"{prefix}/*/meta"
                    raise HandshakeError(
                        f"no policy server answered on {where} within {connect_timeout:.0f} s; start `kf-serve`, "
                        "check --connect (the server's listen endpoint) and --key"
                    )
                time.sleep(0.1)
            keys = keys or PolicyKeys(policy=name, prefix=prefix)
            log.info("connected to %s, replicas %s", keys.base, sorted(metas))
            return cls(session, keys, metas, timeout=timeout, retries=retries, pin_replica=pin, owns_session=owns,
                       busy_poll=busy_poll, max_obs_age_ms=max_obs_age_ms)
        except BaseException:
            if owns:
                session.close()
            raise

    @staticmethod
    def _handshake(session: zenoh.Session, keys: PolicyKeys | None, prefix: str) -> tuple[str, dict[str, Meta]]:
        """(policy key chunk, {replica: Meta}); empty when nobody answered yet."""
        if keys is None:
            found = discover_policies(session, prefix)
            if not found:
                return "", {}
            if len(found) > 1:
                raise HandshakeError(f"several policies are served under '{prefix}': {sorted(found)}; "
                                     f"pick one with --key {prefix}/<policy>")
            name, metas = next(iter(found.items()))
            return name, {m.replica: m for m in metas}
        out = {}
        for buf in _get_all(session, keys.meta, 1.0):
            try:
                m = decode_meta(buf)
            except ProtocolError as e:
                raise HandshakeError(f"the server on {keys.meta} is not compatible: {e.message}") from None
            out[m.replica] = m
        if out:
            specs = {m.replica: (m.policy.obs_spec, m.policy.action_dim, m.policy.horizon) for m in out.values()}
            first = next(iter(specs.values()))
            odd = [r for r, s in specs.items() if s != first]
            if odd:
                raise HandshakeError(f"replicas of {keys.base} serve different specs ({odd} differ from the "
                                     "first); run the same checkpoint on every replica or give them different --name")
        return keys.policy, out

    # ------------------------------------------------------------------ replicas
    def _on_alive(self, sample: zenoh.Sample) -> None:
        replica = self.keys.replica_of(str(sample.key_expr))
        if replica is None:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._live.add(replica)
            else:
                self._live.discard(replica)
            self._lock.notify_all()

    def live_replicas(self) -> list[str]:
        with self._lock:
            return sorted(self._live)

    @property
    def metadata(self) -> PolicyMetadata:
        return self.meta.policy

    def _pick(self, avoid: set[str], wait: float) -> str | None:
        """A live replica: the pinned one, else the current one, else any other; waits up to `wait` s."""
        with self._lock:
            def ready():
                if self.pin_replica:
                    return self.pin_replica in self._live
                return bool(self._live)
            if not self._lock.wait_for(ready, timeout=wait):
                return None
            if self.pin_replica:
                return self.pin_replica
            fresh = sorted(self._live - avoid)
            if self._current in self._live and self._current not in avoid:
                return self._current
            choice = fresh[0] if fresh else sorted(self._live)[0]
            return choice

    def _querier(self, replica: str) -> zenoh.Querier:
        q = self._queriers.get(replica)
        if q is None:
            with self._lock:
                q = self._queriers.get(replica)
                if q is None:
                    q = self.session.declare_querier(self.keys.act(replica), timeout=self.timeout)
                    self._queriers[replica] = q
        return q

    def _check_new_replica(self, replica: str) -> None:
        """A replica that came up after connect (a restarted server) must serve the same spec."""
        if replica in self._metas:
            return
        for buf in _get_all(self.session, self.keys.meta, self.timeout):
            try:
                m = decode_meta(buf)
            except ProtocolError:
                continue
            self._metas[m.replica] = m
        m = self._metas.get(replica)
        p = self.meta.policy
        if m is not None and (m.policy.obs_spec, m.policy.action_dim, m.policy.horizon) != (p.obs_spec, p.action_dim,
                                                                                           p.horizon):
            raise HandshakeError(f"replica {replica} of {self.keys.base} serves a different spec than the one this "
                                 "client connected to; restart the client")

    # ------------------------------------------------------------------ act
    def act(self, obs: Mapping[str, np.ndarray], *, episode: int | str | None = None, step: int = 0,
            nfe: int | None = None, seed: int | None = None, recording: str | None = None,
            rec_step: int | None = None, obs_time: float | None = None, prefix: np.ndarray | None = None) -> Chunk:
        """One chunk for stacked observations ``obs[k]: (n_obs_steps, *shape)``.

        recording / rec_step: the Rerun recording id the server logs this chunk into, and the
        observation's step on that recording's timeline (default ``step``).
        obs_time: ``time.monotonic()`` when the observation was taken (default: now). Its age goes with
        the request (protocol 2), and a chunk that arrives after ``max_obs_age_ms`` is refused here
        (``stale_obs``) whatever the server said.
        prefix: (k, action_dim) actions this client will still execute at steps step .. step + k - 1
        (real-time chunking; a replica of protocol 1 gets no prefix).

        Raises PolicyTimeout when no live replica answers within ``timeout`` after ``retries``
        retries, PolicyError when the server refuses the request (bad_shape, non_finite, stale_obs, ...).
        """
        with self._lock:
            request_id = next(self._ids)
            self.counters["requests"] += 1
        t_obs = time.monotonic() if obs_time is None else float(obs_time)
        req = ActRequest(id=request_id, obs=dict(obs), episode=episode, step=step, nfe=nfe, seed=seed,
                         recording=recording, rec_step=rec_step,
                         prefix=None if prefix is None else np.asarray(prefix, np.float32))
        avoid: set[str] = set()
        failovers = 0
        last = "no live replica"
        for attempt in range(1 + self.retries):
            replica = self._pick(avoid, wait=self.timeout)
            if replica is None:
                last = f"no live replica of {self.keys.base} appeared within {self.timeout:.2f} s"
                break
            failovers += self._switch_to(replica)
            if attempt:
                with self._lock:
                    self.counters["retries"] += 1
            req.v = self._metas[replica].act_version() if replica in self._metas else self.meta.act_version()
            req.obs_age_ms = (time.monotonic() - t_obs) * 1e3 if req.v >= 2 else None
            payload = self._encode(req)
            t0 = time.perf_counter()
            result, zenoh_error = self._ask(replica, payload)
            rtt = (time.perf_counter() - t0) * 1e3
            if zenoh_error is not None:
                last = f"replica {replica}: {zenoh_error}"
            if isinstance(result, ActReply):
                age = (time.monotonic() - t_obs) * 1e3
                if self.max_obs_age_ms is not None and age > self.max_obs_age_ms:
                    with self._lock:
                        self.counters["stale"] += 1
                    raise PolicyError(STALE_OBS, f"the chunk for step {step} arrived {age:.1f} ms after its observation "
                                                 f"was taken, over max_obs_age_ms {self.max_obs_age_ms:g}; not executed",
                                      result.replica)
                if result.v >= 2 and (result.episode != episode or result.step != step):
                    raise PolicyError("internal", f"reply for episode {result.episode!r} step {result.step} arrived for "
                                                  f"episode {episode!r} step {step}", result.replica)
                return self._chunk(result, request_id, step, rtt, attempt + 1, failovers)
            if isinstance(result, ErrorReply):
                if result.code != OVERLOADED:
                    raise PolicyError(result.code, result.message, result.replica)
                last = f"replica {replica} is overloaded: {result.message}"
            elif result is None and last.startswith("no live"):
                last = f"replica {replica} gave no reply (it is going away)"
            with self._lock:
                self.counters["timeouts"] += 1
            avoid.add(replica)
        raise PolicyTimeout(f"request {request_id} to {self.keys.base} failed after {1 + self.retries} attempt(s) "
                            f"of {self.timeout:.2f} s: {last}")

    def _encode(self, req: ActRequest) -> bytes:
        """The request's bytes; refused here when over the server's limit (its Zenoh would drop it unanswered)."""
        payload = encode(req)
        if len(payload) > self.meta.max_message_bytes:
            raise PolicyError(TOO_LARGE, f"the request is {len(payload)} bytes, {self.keys.base} takes at most "
                                         f"{self.meta.max_message_bytes}; send the observation its obs_spec describes "
                                         f"({ {k: v.shape for k, v in self.meta.policy.obs_spec.items()} } per step)")
        return payload

    def _switch_to(self, replica: str) -> int:
        """Make ``replica`` the current one (checking its spec when new); 1 if that is a failover, else 0."""
        if replica == self._current:
            return 0
        moved = self._current is not None
        if moved:
            with self._lock:
                self.counters["failovers"] += 1
            log.warning("failing over from replica %s to %s", self._current, replica)
        self._check_new_replica(replica)
        self._current = replica
        return int(moved)

    def _ask(self, replica: str, payload: bytes) -> tuple[ActReply | ErrorReply | None, str | None]:
        """One query to one replica: (the decoded reply or None, Zenoh's own error text or None). One reply
        per request: the query's final message is not waited for."""
        r = self._first_reply(self._querier(replica).get(payload=payload))
        if r is None:
            return None, None
        if r.ok is not None:
            return decode_reply(r.ok.payload.to_bytes()), None
        try:
            return decode_reply(r.err.payload.to_bytes()), None
        except ProtocolError:  # a Zenoh error, e.g. 'Timeout'
            return None, r.err.payload.to_string()

    def _first_reply(self, replies) -> "zenoh.Reply | None":
        """The first reply of a query, or None when the query ends without one (the queryable went away).
        Zenoh's querier timeout answers with an error reply, so neither way waits past ``timeout``."""
        if not self.busy_poll:
            for r in replies:
                return r
            return None
        deadline = time.monotonic() + self.timeout + 1.0  # Zenoh times out first; a fallback only
        while True:
            try:
                r = replies.try_recv()
            except zenoh.ZError:  # the channel closed without a reply
                return None
            if r is not None:
                return r
            if time.monotonic() > deadline:
                for r in replies:  # blocking from here on: the channel answers or closes
                    return r
                return None
            os.sched_yield()  # let the thread that delivers the reply run, without going to sleep

    def _chunk(self, rep: ActReply, request_id: int, step: int, rtt: float, attempts: int, failovers: int) -> Chunk:
        if rep.id != request_id:
            raise PolicyError("internal", f"reply for request {rep.id!r} arrived for request {request_id}", rep.replica)
        p = self.meta.policy
        if rep.actions.shape != (p.horizon, p.action_dim):
            raise PolicyError("internal", f"chunk of shape {rep.actions.shape}, the meta promised "
                                          f"({p.horizon}, {p.action_dim})", rep.replica)
        return Chunk.from_reply(rep, step=step, rtt_ms=rtt, attempts=attempts, failovers=failovers)

    # ------------------------------------------------------------------ misc
    def stats(self, replica: str | None = None) -> dict:
        """The stats of one replica (default: the current or any live one)."""
        replica = replica or self._current or (self.live_replicas() or [None])[0]
        if replica is None:
            raise PolicyTimeout(f"no live replica of {self.keys.base}")
        for buf in _get_all(self.session, self.keys.stats(replica), self.timeout):
            return decode_stats(buf)
        raise PolicyTimeout(f"replica {replica} did not answer its stats within {self.timeout:.2f} s")

    def close(self) -> None:
        try:
            self._alive_sub.undeclare()
        except Exception:
            pass
        for q in self._queriers.values():
            try:
                q.undeclare()
            except Exception:
                pass
        self._queriers.clear()
        if self._owns:
            self.session.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
