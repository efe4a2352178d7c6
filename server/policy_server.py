"""`PolicyServer`: serves one `Policy` over Zenoh, batching queued requests into one `infer` call.

The batching core takes typed requests: ``submit(ActRequest, done)`` validates the request once
(keys, dtype, shape, finiteness, prefix) and queues it, or refuses it at once; ``done`` gets the typed
answer, an ActReply or an ErrorReply. Bytes and ``zenoh.Query`` stay in the Zenoh front end
(``_on_act``): it refuses an oversized payload, decodes the bytes, submits, and encodes the answer into
the query's reply. The openpi endpoint (server/openpi_ws.py) is a second front end on the same submit.

Threads: a front end's own thread (Zenoh's callback, the openpi endpoint's loop) decodes, validates
and queues; one worker thread takes whatever is queued, up to ``max_batch``, runs it through ``infer``
at once (grouped by NFE) and answers. The worker never waits for a batch to fill, so an idle server
adds no delay to a lone client. meta and stats are answered from the callback (no model work).
"""

from __future__ import annotations

import hmac
import logging
import os
import queue
import random
import threading
import time
import traceback
from collections import defaultdict
from dataclasses import dataclass
from typing import Callable

import numpy as np
import zenoh

import koopmanflow
from koopmanflow.protocol import (BAD_REQUEST, BAD_SHAPE, INTERNAL, NON_FINITE_OUTPUT, OVERLOADED, RELOAD_FAILED, STALE_OBS,
                                  TOO_LARGE,
                                  UNAUTHORIZED, ActReply, ActRequest, ErrorReply, Limits, Meta, Policy, PolicyKeys,
                                  PolicyMetadata,
                                  ProtocolError, ReloadReply, ReloadRequest, decode_request, encode, encode_stats,
                                  new_replica_id, unpackb)
from koopmanflow.protocol.codec import encoded_size
from koopmanflow.protocol.messages import BASE_VERSION
from koopmanflow.cliargs import arg
from koopmanflow.protocol.policy import request_limit

from .stats import ServerStats
from koopmanflow.protocol.validate import ObsWording, validate_obs

log = logging.getLogger("koopmanflow.server")
DEFAULT_MAX_BATCH = 16  # requests per forward pass (kf-serve --max-batch)
_STOP = object()
Done = Callable[[ActReply | ErrorReply], None]
"""What ``PolicyServer.submit`` answers: called once with the ActReply or the ErrorReply."""


def _too_large(n: int, limit: int) -> str:
    return (f"the request is {n} bytes, this server takes at most {limit} (meta's max_message_bytes); send the "
            "observation the policy's obs_spec describes")


def _unreadable(e: Exception) -> str:
    return (f"the request could not be read ({type(e).__name__}: {e}); see docs/protocol.md for the act "
            "request's fields")


class _Once:
    """A request's ``done``, answered at most once; ``called`` tells the worker's fallback (a batch that
    failed after some of its replies went out) which requests are still unanswered."""

    __slots__ = ("fn", "called")

    def __init__(self, fn: Done):
        self.fn, self.called = fn, False

    def __call__(self, answer: ActReply | ErrorReply) -> None:
        if self.called:
            return
        self.called = True
        self.fn(answer)


class _ZenohDone:
    """The ``done`` of one act query: encodes the typed answer into its reply, then drops the query.
    A failed reply raises (the server then does not count it as replied)."""

    __slots__ = ("_q", "_key")

    def __init__(self, q: zenoh.Query, key: str):
        self._q, self._key = q, key

    def __call__(self, rep: ActReply | ErrorReply) -> None:
        try:
            if isinstance(rep, ActReply):
                self._q.reply(self._key, encode(rep))
            else:
                self._q.reply_err(encode(rep))
        finally:
            try:
                self._q.drop()
            except Exception:
                pass


def _checkpoint_of(meta: PolicyMetadata) -> str:
    """The checkpoint id a policy's metadata names ('<name>@<hash>'; '' if none)."""
    return str(meta.extra.get("checkpoint", ""))


def parse_delay(text: str) -> tuple[float, float]:
    """'MEAN[:JITTER]' in ms -> (mean, jitter) (kf-serve --inject-delay-ms)."""
    mean, _, jitter = text.partition(":")
    try:
        out = (float(mean), float(jitter or 0))
    except ValueError:
        raise ValueError(f"--inject-delay-ms takes MEAN[:JITTER] in milliseconds, e.g. 50 or 50:10, got {text!r}") from None
    if not 0 <= out[1] <= out[0]:
        raise ValueError(f"--inject-delay-ms takes MEAN[:JITTER] with 0 <= JITTER <= MEAN, got {text!r}")
    return out


@dataclass
class ServerConfig:
    """What one replica serves under which keys, and how it queues. Every field made with ``arg`` is
    also a kf-serve flag of the same name (koopmanflow/cliargs.py): an option is declared here once.
    ``limits``: the decoder's limits; ``limits.max_message_bytes`` None means the policy's own
    (``request_limit``: twice its observation bytes plus 64 KiB); a larger request is answered
    `too_large` from the callback, before it is queued (kf-serve sets it from --max-message-bytes)."""

    prefix: str = arg("kf", help="key prefix: the policy is served under <prefix>/<name>/...")
    name: str | None = arg(None, help="policy key chunk (default: the checkpoint's name)")
    replica: str | None = arg(None, help="replica id (default: random)")
    max_batch: int = arg(DEFAULT_MAX_BATCH, help="most queued requests run in one forward pass (1 turns batching off)")
    max_queue: int = arg(256, help="queued requests beyond which it answers overloaded")
    max_queue_bytes: int = arg(64 * 1024 * 1024, metavar="N",
                               help="queued request bytes beyond which it answers overloaded (default 64 MiB)")
    limits: Limits | None = None
    busy_poll: bool = arg(False, help="the worker polls for requests instead of sleeping on its queue: lower latency, "
                                      "one core kept busy even when idle (pair with kf-client --busy-poll; for "
                                      "servers with cores to spare)")
    admin_token: str | None = arg(None, env="KF_ADMIN_TOKEN", metavar="TOKEN",
                                  help="accept reload requests carrying this token on <prefix>/<policy>/admin/<replica> "
                                       "(default: $KF_ADMIN_TOKEN; none: no admin key). SIGHUP reloads --ckpt either way")
    max_obs_age_ms: float | None = arg(None, metavar="MS",
                                       help="refuse, with error code stale_obs, a request whose observation would be "
                                            "older than this when its chunk goes out (its sent age plus the time here; "
                                            "protocol-1 clients send no age and are served as before). Default: no limit")
    inject_delay_ms: tuple[float, float] | None = arg(None, parse=parse_delay, metavar="MEAN[:JITTER]",
                                                      help="TEST AID, never on a robot: add MEAN +- JITTER ms "
                                                           "(uniform) to every inference, to measure a client's "
                                                           "real-time execution against a slow policy (docs/deploy.md)")

    def __post_init__(self):
        if self.max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {self.max_batch}")
        if self.max_queue < self.max_batch:
            raise ValueError(f"max_queue ({self.max_queue}) must be >= max_batch ({self.max_batch})")
        if self.max_queue_bytes < 1:
            raise ValueError(f"max_queue_bytes must be >= 1, got {self.max_queue_bytes}")
        if self.max_obs_age_ms is not None and not self.max_obs_age_ms > 0:
            raise ValueError(f"max_obs_age_ms must be > 0 (milliseconds), got {self.max_obs_age_ms}")
        if self.inject_delay_ms is not None:
            mean, jitter = self.inject_delay_ms
            if not 0 <= jitter <= mean:
                raise ValueError(f"inject_delay_ms must be MEAN[:JITTER] with 0 <= JITTER <= MEAN, got {mean}:{jitter}")


class PolicyServer:
    """Declare the queryables and the liveliness token of one replica on an open Zenoh session.

    Use as a context manager, or ``start()`` / ``stop()``. ``stop()`` withdraws the liveliness
    token and the act queryable first, then answers every request already queued, then returns.
    """

    def __init__(self, policy: Policy, session: zenoh.Session, config: ServerConfig | None = None, *,
                 telemetry=None, loader: Callable[[str | None], Policy] | None = None):
        """``telemetry``: an optional ServerTelemetry (koopmanflow/telemetry/server.py) told about every served chunk
        after its reply went out (it only queues; the logging runs on its own thread).
        ``loader(ckpt)``: makes the Policy a reload asks for (ckpt None: the one started with, read again)."""
        self.policy = policy
        self.loader = loader
        self._reload_lock = threading.Lock()
        self.telemetry = telemetry
        self.session = session
        self.config = config or ServerConfig()
        self.meta_policy = policy.metadata
        self.replica = self.config.replica or new_replica_id()
        self.keys = PolicyKeys(policy=self.config.name or self.meta_policy.name, prefix=self.config.prefix)
        self.stats = ServerStats()
        self.limits = self.config.limits or Limits(max_message_bytes=request_limit(self.meta_policy))
        self._set_meta(self.meta_policy)
        self._act_key = self.keys.act(self.replica)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._worker: threading.Thread | None = None
        self._entities: list = []
        self._act = None
        self._token = None
        self._stopped = threading.Event()
        self._lock = threading.Lock()
        self._queued_bytes = 0
        self._bytes_lock = threading.Lock()
        self._delay_rng = random.Random(0)  # inject_delay_ms draws

    def _set_meta(self, mp: PolicyMetadata) -> None:
        self.meta = Meta(
            policy=mp, replica=self.replica, max_batch=self.config.max_batch,
            server_version=koopmanflow.__version__, max_message_bytes=self.limits.max_message_bytes,
            extra={"checkpoint": _checkpoint_of(mp)},
        )
        self._meta_bytes = encode(self.meta)

    @property
    def checkpoint(self) -> str:
        """Which checkpoint serves now ('<name>@<hash>', from the policy's metadata; '' if it says none)."""
        return _checkpoint_of(self.meta_policy)

    def swap(self, policy: Policy) -> str:
        """Serve ``policy`` from the next batch on; a batch already running finishes on the old one, and
        nothing queued is dropped. Refused (ValueError, the old policy serving on) when its observation
        or action spec differs. Returns the previous checkpoint id."""
        old, new = self.meta_policy, policy.metadata
        diff = [f for f in ("obs_spec", "action_dim", "horizon", "n_obs_steps", "n_action_steps")
                if getattr(old, f) != getattr(new, f)]
        if diff:
            raise ValueError("the new checkpoint's " + ", ".join(
                f"{f} {getattr(new, f)!r} differs from the served {getattr(old, f)!r}" for f in diff) +
                "; a reload keeps the spec (start a new policy name for a new spec)")
        previous = self.checkpoint
        self.policy, self.meta_policy = policy, new  # the worker reads both once per batch
        self._set_meta(new)
        return previous

    def reload(self, ckpt: str | None = None) -> ReloadReply:
        """Load a policy with the loader (slow, off the worker: the old one serves meanwhile) and swap to
        it. Raises RuntimeError (no loader) or ValueError / CheckpointError (the old policy serving on)."""
        if self.loader is None:
            raise RuntimeError("this server was started without a loader: it cannot reload")
        with self._reload_lock:
            t0 = time.perf_counter()
            policy = self.loader(ckpt)
            load_s = time.perf_counter() - t0
            previous = self.swap(policy)
        log.info("reloaded: %s -> %s (%.1f s)", previous, self.checkpoint, load_s)
        return ReloadReply(checkpoint=self.checkpoint, previous=previous, load_s=round(load_s, 3), replica=self.replica)

    @property
    def act_key(self) -> str:
        """The key this replica answers act requests on."""
        return self._act_key

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> "PolicyServer":
        self._worker = threading.Thread(target=self._run, name=f"kf-worker-{self.replica}", daemon=True)
        self._worker.start()
        s = self.session
        self._entities.append(s.declare_queryable(self.keys.meta, self._on_meta))
        self._entities.append(s.declare_queryable(self.keys.stats(self.replica), self._on_stats))
        self._act = s.declare_queryable(self._act_key, self._on_act)
        if self.config.admin_token and self.loader is not None:
            self._entities.append(s.declare_queryable(self.keys.admin(self.replica), self._on_admin))
        self._token = s.liveliness().declare_token(self.keys.alive(self.replica))
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Stop taking requests, answer the queued ones, undeclare everything. Idempotent."""
        with self._lock:
            if self._stopped.is_set():
                return
            self._stopped.set()
        for ent in (self._token, self._act):
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:  # session already closed
                    pass
        self._queue.put(_STOP)
        if self._worker is not None:
            self._worker.join(timeout)
        # anything that slipped in after the stop marker is refused, never left hanging
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if item is not _STOP:
                self._release_bytes(item[4])
                self._refuse(item[0], OVERLOADED, "the replica is shutting down; retry on another replica")
        for ent in self._entities:
            try:
                ent.undeclare()
            except Exception:
                pass
        self._entities.clear()

    def __enter__(self) -> "PolicyServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---------------------------------------------------------------- the batching core
    def submit(self, request: ActRequest, done: Done, *, wording: ObsWording | None = None,
               nbytes: int | None = None, arrived: float | None = None) -> None:
        """Validate one typed act request and queue it for the worker, or refuse it at once (invalid,
        shutting down, too large, queue full). ``done`` is called exactly once with the ActReply or the
        ErrorReply: from here for a refusal, else from the worker thread (so it must not block; an
        exception it raises counts the reply as failed). Never raises.

        ``wording``: how dtype and shape errors name the observations (default: ``obs['key']``).
        ``nbytes``: the request's size as it arrived (None: the size its Zenoh encoding would have),
        held against max_message_bytes and max_queue_bytes. ``arrived``: its ``time.perf_counter()`` at arrival
        (None: now), from which queue_ms, total_ms and the observation's age count."""
        t_arr = time.perf_counter() if arrived is None else arrived
        done = _Once(done)
        self.stats.arrived()
        if self._stopped.is_set():
            return self._refuse(done, OVERLOADED, "the replica is shutting down; retry on another replica")
        meta = self.meta_policy  # a swap keeps the spec: what is valid now is valid for the batch
        try:
            obs = validate_obs(request, meta, wording)
            prefix = request.prefix
            if prefix is not None and (prefix.shape[1] != meta.action_dim or prefix.shape[0] >= meta.horizon):
                raise ProtocolError(BAD_SHAPE, f"field 'prefix' has shape {prefix.shape}; expected (k, "
                                               f"{meta.action_dim}) with k < horizon {meta.horizon}", request.id)
            n = int(nbytes) if nbytes is not None else encoded_size(request.to_wire())
        except ProtocolError as e:
            return self._refuse(done, e.code, e.message, e.request_id)
        except Exception as e:  # anything else a malformed request trips: its own error, never the batch's
            log.debug("request failed validation:\n%s", traceback.format_exc())
            return self._refuse(done, BAD_REQUEST, _unreadable(e))
        limit = self.limits.max_message_bytes
        if n > limit:
            self._refuse(done, TOO_LARGE, _too_large(n, limit))
        elif self._queue.qsize() >= self.config.max_queue:
            self._refuse(done, OVERLOADED, f"the queue is full ({self.config.max_queue} requests); retry later or "
                                           "on another replica, or start more replicas")
        else:
            with self._bytes_lock:
                full = self._queued_bytes + n > self.config.max_queue_bytes
                if not full:
                    self._queued_bytes += n
            if full:
                self._refuse(done, OVERLOADED, f"the queue holds {self.config.max_queue_bytes} bytes of requests; "
                                               "retry later or on another replica")
                return
            with self._lock:  # stop() sets _stopped under this lock: a put before it precedes the stop marker
                stopping = self._stopped.is_set()
                if not stopping:
                    self._queue.put((done, t_arr, request, obs, n))
            if stopping:  # stop() began while this request was validated: refused, never left unanswered
                self._release_bytes(n)
                self._refuse(done, OVERLOADED, "the replica is shutting down; retry on another replica")

    def reject(self, error: ProtocolError, done: Done | None = None) -> None:
        """A request a front end could not read, so never submitted: counted as arrived and refused, as
        submit counts its refusals, and answered through ``done`` (when given) with the ErrorReply."""
        self.stats.arrived()
        if done is None:
            self.stats.error(error.code)
        else:
            self._refuse(done, error.code, error.message, error.request_id)

    # ---------------------------------------------------------------- Zenoh callbacks (keep them short)
    def _on_act(self, q: zenoh.Query) -> None:
        """The Zenoh front end: payload bytes -> ActRequest -> submit; the answer is encoded into the reply."""
        payload = q.payload
        raw = b"" if payload is None else payload.to_bytes()
        t_arr = time.perf_counter()
        done = _ZenohDone(q, self._act_key)
        n, limit = len(raw), self.limits.max_message_bytes
        if n > limit:  # before decoding anything
            return self.reject(ProtocolError(TOO_LARGE, _too_large(n, limit)), done)
        try:
            req = decode_request(raw, self.limits)
        except ProtocolError as e:
            return self.reject(e, done)
        except Exception as e:
            log.debug("request failed to decode:\n%s", traceback.format_exc())
            return self.reject(ProtocolError(BAD_REQUEST, _unreadable(e)), done)
        self.submit(req, done, nbytes=n, arrived=t_arr)

    def _release_bytes(self, n: int) -> None:
        with self._bytes_lock:
            self._queued_bytes -= n

    def _on_admin(self, q: zenoh.Query) -> None:
        """A reload request: checked here, run on a thread of its own (loading takes seconds), answered there."""
        done = _ZenohDone(q, self.keys.admin(self.replica))
        try:
            payload = q.payload
            req = ReloadRequest.from_wire(unpackb(b"" if payload is None else payload.to_bytes(), self.limits))
        except ProtocolError as e:
            return self._refuse(done, e.code, e.message)
        if not hmac.compare_digest(req.token.encode(), str(self.config.admin_token).encode()):
            return self._refuse(done, UNAUTHORIZED, "wrong admin token (kf-serve --admin-token)")

        def run() -> None:
            try:
                rep = self.reload(req.ckpt)
                q.reply(self.keys.admin(self.replica), encode(rep))
            except Exception as e:  # a bad path, a corrupt file, another spec: the old policy serves on
                log.error("reload of %s failed: %s", req.ckpt or "the started checkpoint", e)
                self._refuse(done, RELOAD_FAILED, f"{type(e).__name__}: {e}; still serving {self.checkpoint}")
                return
            finally:
                try:
                    q.drop()
                except Exception:
                    pass

        threading.Thread(target=run, name=f"kf-reload-{self.replica}", daemon=True).start()

    def _on_meta(self, q: zenoh.Query) -> None:
        with q:
            q.reply(self.keys.meta, self._meta_bytes)

    def _on_stats(self, q: zenoh.Query) -> None:
        snap = self.stats.snapshot()
        snap.update(replica=self.replica, policy=self.keys.policy, queued=self._queue.qsize(),
                    queued_bytes=self._queued_bytes, max_batch=self.config.max_batch)
        with q:
            q.reply(self.keys.stats(self.replica), encode_stats(snap))

    # ---------------------------------------------------------------- worker
    def _spin_get(self):
        """The next queued item, polling (busy_poll). os.sched_yield releases the GIL on each pass, so
        Zenoh's callback thread can take it to queue a request; under heavy load it may still wait
        for the GIL (measured here: p99 0.74 ms with both sides polling)."""
        get_nowait, yield_ = self._queue.get_nowait, os.sched_yield
        while True:
            try:
                return get_nowait()
            except queue.Empty:
                yield_()

    def _run(self) -> None:
        get, get_nowait, n_max = self._queue.get, self._queue.get_nowait, self.config.max_batch
        if self.config.busy_poll:
            get = self._spin_get
        while True:
            item = get()
            if item is _STOP:
                return
            batch = [item]
            stop = False
            while len(batch) < n_max:
                try:
                    item = get_nowait()
                except queue.Empty:
                    break
                if item is _STOP:
                    stop = True
                    break
                batch.append(item)
            self._release_bytes(sum(it[4] for it in batch))  # one lock per batch, not per request
            try:
                self._process(batch)
            except Exception:  # never let the worker die: answer everything in the batch
                log.error("worker failed on a batch:\n%s", traceback.format_exc())
                for done, *_ in batch:
                    if not done.called:  # a part of the batch may have been answered before the failure
                        self._refuse(done, INTERNAL, "the server failed on this batch; see the server log")
            if stop:
                return

    def _process(self, batch: list) -> None:
        t_start = time.perf_counter()
        policy, meta = self.policy, self.meta_policy  # one policy per batch, even mid-swap
        ckpt = _checkpoint_of(meta)
        groups: dict[int, list] = defaultdict(list)
        for done, t_arr, req, obs, _ in batch:  # validated by submit
            if self._too_old(req, t_arr):
                self._refuse(done, STALE_OBS, self._stale_message(req, t_arr), req.id, req.v)
                continue
            groups[req.nfe or meta.default_nfe].append((done, t_arr, req, obs))
        for nfe, items in groups.items():
            self._infer_group(policy, meta, ckpt, nfe, items, t_start)

    def _infer_group(self, policy: Policy, meta: PolicyMetadata, ckpt: str, nfe: int, items: list,
                     t_start: float) -> None:
        n = len(items)
        try:
            if n == 1:  # a copy: decoded arrays are read-only views on the message
                stacked = {k: np.array(v[None]) for k, v in items[0][3].items()}
            else:
                stacked = {k: np.stack([it[3][k] for it in items]) for k in meta.obs_spec}
            t0 = time.perf_counter()
            prefixes = [it[2].prefix for it in items]
            if getattr(policy, "accepts_prefix", False) and any(p is not None for p in prefixes):
                out = policy.infer(stacked, nfe=nfe, seeds=[it[2].seed for it in items], prefixes=prefixes)
            else:  # a policy that takes no prefix (or none was sent): the plain call
                out = policy.infer(stacked, nfe=nfe, seeds=[it[2].seed for it in items])
            used = np.asarray(out.get("prefix_used", np.zeros(n, bool)), bool).reshape(-1)
            if used.shape != (n,):
                used = np.zeros(n, bool)
            if self.config.inject_delay_ms is not None:  # the test aid: a slower policy
                mean, jitter = self.config.inject_delay_ms
                time.sleep(max(0.0, self._delay_rng.uniform(mean - jitter, mean + jitter)) / 1e3)
            t1 = time.perf_counter()
            actions = np.asarray(out["actions"], dtype=np.float32)
            e_inv = np.asarray(out["energy_inv"], dtype=np.float32)
            e_var = np.asarray(out["energy_var"], dtype=np.float32)
            T, A = meta.horizon, meta.action_dim
            if actions.shape != (n, T, A) or e_inv.shape != (n, T) or e_var.shape != (n, T):
                raise RuntimeError(f"policy returned actions {actions.shape}, energies {e_inv.shape}/{e_var.shape}; "
                                   f"expected ({n}, {T}, {A}) and ({n}, {T})")
        except Exception as e:
            log.error("policy.infer failed (batch of %d, nfe %d):\n%s", n, nfe, traceback.format_exc())
            for done, _, req, _ in items:
                self._refuse(done, INTERNAL, f"inference failed: {type(e).__name__}: {e}", req.id, req.v)
            return
        infer_ms = (t1 - t0) * 1e3
        self.stats.batch(n, infer_ms)
        finite = np.isfinite(actions).all(axis=(1, 2)) & np.isfinite(e_inv).all(axis=1) & np.isfinite(e_var).all(axis=1)
        served = []
        for i, (done, t_arr, req, _) in enumerate(items):
            if not finite[i]:  # e.g. finite but extreme observations far outside the training data
                self._refuse(done, NON_FINITE_OUTPUT, "the policy's chunk for this observation holds NaN or inf (is "
                                                      "the observation far outside what the policy was trained "
                                                      "on?); no actions are sent", req.id, req.v)
                continue
            if self._too_old(req, t_arr):  # aged while it was computed: never sent as ok
                self._refuse(done, STALE_OBS, self._stale_message(req, t_arr), req.id, req.v)
                continue
            queue_ms = (t_start - t_arr) * 1e3
            total_ms = (time.perf_counter() - t_arr) * 1e3
            rep = ActReply(id=req.id, actions=actions[i], energy_inv=e_inv[i], energy_var=e_var[i],
                           queue_ms=queue_ms, infer_ms=infer_ms, total_ms=total_ms, replica=self.replica,
                           batch=n, nfe=nfe, checkpoint=ckpt, episode=req.episode, step=req.step,
                           obs_age_ms=None if req.obs_age_ms is None else req.obs_age_ms + total_ms,
                           prefix_used=bool(used[i]), v=req.v)
            # counted before it is sent: a client that reads the stats right after its reply sees it
            self.stats.replied(queue_ms, total_ms)
            try:
                done(rep)
            except Exception as e:  # the querier may be gone; nothing to answer
                self.stats.unreplied()
                log.debug("reply to %s failed: %s", req.id, e)
            served.append((i, req, queue_ms, total_ms))
        if self.telemetry is not None:  # after every reply of the batch went out: queue puts only
            try:
                for i, req, queue_ms, total_ms in served:
                    self.telemetry.chunk(req.recording, self.replica, req.step if req.rec_step is None else req.rec_step,
                                         e_inv[i], e_var[i], nfe, n, queue_ms, infer_ms, total_ms)
            except Exception:  # the recording loses this batch; the replies went out
                log.error("telemetry failed on a batch:\n%s", traceback.format_exc())

    def _too_old(self, req, t_arr: float) -> bool:
        limit = self.config.max_obs_age_ms
        return (limit is not None and req.obs_age_ms is not None
                and req.obs_age_ms + (time.perf_counter() - t_arr) * 1e3 > limit)

    def _stale_message(self, req, t_arr: float) -> str:
        age = req.obs_age_ms + (time.perf_counter() - t_arr) * 1e3
        return (f"the observation of step {req.step} is {age:.1f} ms old (sent {req.obs_age_ms:.1f} ms after it was "
                f"taken, then {age - req.obs_age_ms:.1f} ms here); this replica serves observations up to "
                f"{self.config.max_obs_age_ms:g} ms old (kf-serve --max-obs-age-ms): send a fresh one")

    def _refuse(self, done: Done, code: str, message: str, request_id=None, version: int | None = None) -> None:
        self.stats.error(code)
        try:
            done(ErrorReply(code=code, message=message, id=request_id, replica=self.replica, v=version or BASE_VERSION))
        except Exception as e:
            log.debug("error reply failed: %s", e)
