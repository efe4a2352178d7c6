"""An openpi-compatible websocket endpoint for kf-serve (``kf-serve --openpi-port PORT``).

An unmodified ``openpi_client.websocket_client_policy.WebsocketClientPolicy(host, port, api_key=...)``
(Physical Intelligence's openpi-client, 0.1.2 on PyPI) gets KoopmanFlow action chunks from it. The wire
implemented here is openpi's, as read in the Physical-Intelligence/openpi repository
(``packages/openpi-client/src/openpi_client/websocket_client_policy.py`` and ``msgpack_numpy.py``, and
the reference server ``src/openpi/serving/websocket_policy_server.py``); the code is this project's own:

- the client opens a websocket (no compression); with an api key it sends the HTTP header
  ``Authorization: Api-Key <key>``. A server configured with a key answers a missing or wrong one with
  HTTP 401 and a line saying which (the client raises ``websockets.exceptions.InvalidStatus``);
- the server's first frame is a binary frame: a metadata dict, msgpack-numpy packed (what
  ``get_server_metadata()`` returns; :meth:`OpenpiEndpoint.metadata` lists the fields);
- then every client frame is one packed observation dict and every reply one packed dict (``infer``
  returns it as it is): ``actions`` float32 (T, A), ``energy_inv`` and ``energy_var`` float32 (T,),
  ``server_timing`` (openpi's ``infer_ms`` and ``prev_total_ms``, plus this server's ``queue_ms`` and
  ``total_ms``), ``checkpoint``, ``replica``, ``batch``, ``nfe`` and ``ignored_keys``;
- a failed request is answered with a TEXT frame, which openpi's client raises as
  ``RuntimeError("Error in inference server:\\n<text>")``. openpi's own server sends a traceback and
  closes the connection; this one sends ``[<code>] <message>`` (a wire error code of
  koopmanflow.protocol.errors and what was wrong and expected) and keeps the connection serving: the
  client's next ``infer`` works.

msgpack-numpy (openpi's format, re-implemented in :func:`packb` / :func:`unpackb`): an ndarray is a map
``{b"__ndarray__": True, b"data": <raw bytes, C order>, b"dtype": <numpy dtype.str, e.g. "<f4">,
b"shape": [dims]}``, a numpy scalar ``{b"__npgeneric__": True, b"data": <number>, b"dtype": ...}``. Only
the dtypes of ``koopmanflow.protocol.ALLOWED_DTYPES`` are read or written (looked up in a table, never
parsed); object, void, string and complex arrays are refused, so nothing can reach pickle.

Observation keys (openpi clients use free-form names) map onto the checkpoint's ``obs_spec`` by
:func:`spec_key_for`: a key equal to a spec key is that key; ``observation/<key>`` and
``observation.<key>`` are ``<key>``; ``state`` (also ``observation/state``, ``observation.state``) is
``agent_pos`` when the spec has no ``state`` of its own. Keys that map to no spec key are ignored (openpi
clients send prompts and camera images a KoopmanFlow checkpoint does not take) and listed in the reply's
``ignored_keys``; a misspelt needed key still fails, as that spec key is then missing. The optional
request fields ``nfe``, ``seed`` and ``step`` (integers) may be given in the same dict.

Every request goes through the PolicyServer's own batching worker (``PolicyServer.submit``), encoded as
the project's act request, so openpi and Zenoh clients share batches, limits, stats and reloads. The
endpoint's asyncio loop runs on its own thread and only hands bytes to the worker's queue; the worker's
answer comes back through ``loop.call_soon_threadsafe``, so the worker never waits on a websocket.
"""

from __future__ import annotations

import asyncio
import hmac
import http
import itertools
import logging
import math
import threading
import time
import traceback
from typing import Any

import msgpack
import numpy as np

from koopmanflow.protocol import (ALLOWED_DTYPES, BAD_REQUEST, BAD_SHAPE, INTERNAL, MAX_NFE, TOO_LARGE, ActRequest,
                                  ErrorReply, PolicyMetadata, ProtocolError, decode_reply, encode)
from koopmanflow.protocol.codec import MAX_NDIM

log = logging.getLogger("koopmanflow.server.openpi")

# ------------------------------------------------------------------------------------------ msgpack-numpy codec
_ND, _NPG = b"__ndarray__", b"__npgeneric__"
_DTYPE_OF: dict[str, np.dtype] = {np.dtype(n).str: np.dtype(n) for n in ALLOWED_DTYPES}
"""dtype.str as openpi writes it ('<f4', '|u1', '|b1', ...) -> dtype; the only dtypes read or written."""
_INT64_MAX = 2**63 - 1


def _dtype(d: Any) -> np.dtype:
    if isinstance(d, bytes):
        d = d.decode("ascii", "replace")
    dt = _DTYPE_OF.get(d) if isinstance(d, str) else None
    if dt is None:
        shown = repr(d) if isinstance(d, (str, int, float, type(None))) else f"a {type(d).__name__}"
        raise ProtocolError(BAD_REQUEST, f"array dtype {shown} is not allowed; allowed: {', '.join(sorted(_DTYPE_OF))} "
                                         f"({', '.join(ALLOWED_DTYPES)}, little-endian); object, string, void and "
                                         "complex arrays are never read")
    return dt


def _decode_array(m: dict) -> np.ndarray:
    dt = _dtype(m.get(b"dtype"))
    data, shape = m.get(b"data"), m.get(b"shape")
    if not isinstance(data, bytes):
        raise ProtocolError(BAD_REQUEST, f"an ndarray's b'data' must be raw bytes, got {type(data).__name__}")
    if not isinstance(shape, list) or len(shape) > MAX_NDIM or not all(
            isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= _INT64_MAX for d in shape):
        raise ProtocolError(BAD_REQUEST, f"an ndarray's b'shape' must be a list of at most {MAX_NDIM} non-negative "
                                         f"integers, got {shape!r}"[:300])
    n = math.prod(shape)
    if n * dt.itemsize != len(data):
        raise ProtocolError(BAD_REQUEST, f"ndarray of shape {shape} and dtype {dt.name} needs {n * dt.itemsize} bytes, "
                                         f"the message carries {len(data)}")
    if n == 0:
        return np.zeros(shape, dt)
    return np.frombuffer(data, dtype=dt).reshape(shape)  # read-only view on the message (zero copy)


def _decode_scalar(m: dict) -> np.generic:
    dt = _dtype(m.get(b"dtype"))
    x = m.get(b"data")
    if not isinstance(x, (bool, int, float)):
        raise ProtocolError(BAD_REQUEST, f"a numpy scalar's b'data' must be a number, got {type(x).__name__}")
    try:
        return dt.type(x)
    except (OverflowError, ValueError, TypeError) as e:
        raise ProtocolError(BAD_REQUEST, f"numpy scalar {x!r} does not fit dtype {dt.name}: {e}") from None


def _object_hook(m: dict) -> Any:
    if _ND in m:
        return _decode_array(m)
    if _NPG in m:
        return _decode_scalar(m)
    return m


def _ext_hook(code: int, data: bytes) -> Any:
    raise ProtocolError(BAD_REQUEST, f"msgpack extension type {code} in an openpi message; openpi's msgpack-numpy "
                                     "sends arrays as maps with b'__ndarray__', never as extension types")


def _encode_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        a = obj if obj.dtype.byteorder != ">" else obj.astype(obj.dtype.newbyteorder("<"))
        if a.dtype.str not in _DTYPE_OF:
            raise ProtocolError(BAD_REQUEST, f"cannot send an array of dtype {obj.dtype}; allowed: {', '.join(ALLOWED_DTYPES)}")
        if a.ndim > MAX_NDIM:
            raise ProtocolError(TOO_LARGE, f"array has {a.ndim} dimensions, at most {MAX_NDIM} are allowed")
        return {_ND: True, b"data": a.tobytes(), b"dtype": a.dtype.str, b"shape": list(a.shape)}
    if isinstance(obj, (np.bool_, np.integer, np.floating)) and obj.dtype.str in _DTYPE_OF:
        return {_NPG: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise ProtocolError(BAD_REQUEST, f"cannot encode a value of type {type(obj).__name__} as msgpack-numpy")


def packb(obj: Any) -> bytes:
    """Bytes of ``obj`` in openpi's msgpack-numpy format (what ``openpi_client.msgpack_numpy.unpackb`` reads)."""
    return msgpack.packb(obj, default=_encode_default, use_bin_type=True)


def unpackb(buf: bytes | bytearray | memoryview, max_bytes: int = 64 * 1024 * 1024) -> Any:
    """Decode one msgpack-numpy message (as ``openpi_client.msgpack_numpy.packb`` writes it); raises
    ProtocolError (bad_request, too_large) on anything else, a refused dtype included."""
    if len(buf) > max_bytes:
        raise ProtocolError(TOO_LARGE, f"message is {len(buf)} bytes, this endpoint takes at most {max_bytes}")
    try:
        return msgpack.unpackb(buf, object_hook=_object_hook, ext_hook=_ext_hook, raw=False, use_list=True,
                               strict_map_key=True)
    except ProtocolError:
        raise
    except msgpack.ExtraData:
        raise ProtocolError(BAD_REQUEST, "trailing bytes after the message; send one msgpack map per frame") from None
    except Exception as e:  # OutOfData, FormatError, StackError, ValueError, TypeError (unhashable key), ...
        raise ProtocolError(BAD_REQUEST, f"not a msgpack-numpy message ({type(e).__name__}: {e}); send the "
                                         "observation dict packed with openpi_client.msgpack_numpy") from None


# ------------------------------------------------------------------------------------------ key mapping
PREFIXES = ("observation/", "observation.")
STATE_ALIAS = ("state", "agent_pos")  # openpi's proprioceptive state -> the project's low-dimensional state
REQUEST_FIELDS = {"nfe": (1, MAX_NFE), "seed": (0, _INT64_MAX), "step": (0, _INT64_MAX)}
"""optional integer fields of a request, given in the observation dict itself (the keys win if they are spec keys)."""


def spec_key_for(key: str, spec_keys) -> str | None:
    """The spec key an openpi observation key names, or None: ``key`` itself if it is a spec key; else
    ``key`` without an ``observation/`` or ``observation.`` prefix if that is one; else ``agent_pos`` for
    ``state`` (bare or prefixed) when the spec has ``agent_pos``."""
    if key in spec_keys:
        return key
    for p in PREFIXES:
        if key.startswith(p):
            key = key[len(p):]
            if key in spec_keys:
                return key
            break
    if key == STATE_ALIAS[0] and STATE_ALIAS[1] in spec_keys:
        return STATE_ALIAS[1]
    return None


def accepted_names(spec_key: str, spec_keys) -> list[str]:
    """Every observation key :func:`spec_key_for` maps onto ``spec_key`` (for the metadata and error messages)."""
    names = [spec_key] + [p + spec_key for p in PREFIXES]
    if spec_key == STATE_ALIAS[1] and STATE_ALIAS[0] not in spec_keys:
        names += [STATE_ALIAS[0]] + [p + STATE_ALIAS[0] for p in PREFIXES]
    return names


def _int_field(name: str, x: Any) -> int:
    lo, hi = REQUEST_FIELDS[name]
    if isinstance(x, np.integer):
        x = int(x)
    if isinstance(x, bool) or not isinstance(x, int) or not lo <= x <= hi:
        shown = repr(x)[:80] if isinstance(x, (int, float, str)) else f"a {type(x).__name__}"
        raise ProtocolError(BAD_REQUEST, f"request field {name!r} must be an integer in [{lo}, {hi}], got {shown}")
    return x


def _expected(meta: PolicyMetadata, k: str) -> str:
    s, n = meta.obs_spec[k], meta.n_obs_steps
    alt = f" or {list(s.shape)}" if n == 1 else ""
    return f"{s.dtype} of shape {[n, *s.shape]}{alt} (n_obs_steps={n} stacked observations of shape {list(s.shape)})"


def map_observation(msg: Any, meta: PolicyMetadata) -> tuple[dict[str, np.ndarray], dict[str, int], list[str]]:
    """An openpi request dict -> (obs by spec key, request fields, ignored keys); raises ProtocolError
    (bad_request: not a dict, bad field; bad_shape: a spec key missing or twice, a wrong dtype or shape)
    saying what was wrong and what the policy expects."""
    if not isinstance(msg, dict):
        raise ProtocolError(BAD_REQUEST, f"an openpi request is a map of observation name -> array, got "
                                         f"{type(msg).__name__}")
    spec = meta.obs_spec
    obs: dict[str, np.ndarray] = {}
    source: dict[str, str] = {}
    fields: dict[str, int] = {}
    ignored: list[str] = []
    for k, v in msg.items():
        if not isinstance(k, str):
            raise ProtocolError(BAD_REQUEST, f"observation names must be strings, got {type(k).__name__} {k!r}"[:200])
        sk = spec_key_for(k, spec)
        if sk is None:
            if k in REQUEST_FIELDS:
                fields[k] = _int_field(k, v)
            else:
                ignored.append(k)
            continue
        if sk in source:
            raise ProtocolError(BAD_SHAPE, f"{source[sk]!r} and {k!r} both name the policy's observation {sk!r}; "
                                           "send one of them")
        source[sk], obs[sk] = k, v
    missing = [k for k in spec if k not in obs]
    if missing:
        need = "; ".join(f"{k!r} ({_expected(meta, k)}), sent as any of {accepted_names(k, spec)}" for k in missing)
        raise ProtocolError(BAD_SHAPE, f"missing observation {need}. Got keys {sorted(map(str, msg))[:20]}"
                                       f"{f', of which ignored {ignored[:20]}' if ignored else ''}")
    n = meta.n_obs_steps
    for sk, a in obs.items():
        s = spec[sk]
        name = repr(sk) if source[sk] == sk else f"{source[sk]!r} (the policy's {sk!r})"
        if not isinstance(a, np.ndarray):
            raise ProtocolError(BAD_SHAPE, f"{name} must be a numpy array, got {type(a).__name__}; expected "
                                           f"{_expected(meta, sk)}")
        if a.dtype != s.np_dtype:
            raise ProtocolError(BAD_SHAPE, f"{name} has dtype {a.dtype.name}, expected {_expected(meta, sk)}; cast it "
                                           f"with .astype(np.{s.dtype}) before sending")
        if a.shape != (n, *s.shape) and not (n == 1 and a.shape == s.shape):
            raise ProtocolError(BAD_SHAPE, f"{name} has shape {list(a.shape)}, expected {_expected(meta, sk)}")
    return obs, fields, ignored


# ------------------------------------------------------------------------------------------ the endpoint
class _Responder:
    """What PolicyServer.submit answers (its zenoh.Query interface): hands the reply bytes to the waiting
    coroutine through ``loop.call_soon_threadsafe``. Never blocks and never raises (the worker calls it)."""

    __slots__ = ("_loop", "_fut")

    def __init__(self, loop: asyncio.AbstractEventLoop, fut: asyncio.Future):
        self._loop, self._fut = loop, fut

    def _set(self, kind: str, payload: bytes | None) -> None:
        fut, self._fut = self._fut, None
        if fut is None:
            return
        try:
            self._loop.call_soon_threadsafe(_resolve, fut, (kind, payload))
        except RuntimeError:  # the loop is closed: the endpoint stopped, nobody waits
            pass

    def reply(self, key, payload) -> None:
        self._set("ok", bytes(payload))

    def reply_err(self, payload) -> None:
        self._set("err", bytes(payload))

    def drop(self) -> None:
        self._set("dropped", None)


def _resolve(fut: asyncio.Future, value) -> None:
    if not fut.done():  # a timed-out or closed connection's future is already cancelled
        fut.set_result(value)


class OpenpiEndpoint:
    """Serve ``server`` (a started PolicyServer) to openpi websocket clients on ``host:port``.

    ``api_key``: required from every client (``Authorization: Api-Key <key>``; ``Bearer <key>`` is taken
    too) when given. Messages are bounded at ``size_factor`` times the server's ``limits.max_message_bytes``
    (websockets' ``max_size``: a larger frame closes the connection with 1009, message too big); the
    factor leaves room for keys this endpoint ignores. ``port`` 0 picks a free port (read ``.port`` after
    ``start()``). Use as a context manager, or ``start()`` / ``stop()``.
    """

    def __init__(self, server, host: str = "127.0.0.1", port: int = 8000, api_key: str | None = None, *,
                 size_factor: int = 4, reply_timeout_s: float = 60.0):
        if not 0 <= int(port) <= 65535:
            raise ValueError(f"openpi port must be in [0, 65535] (0: a free one), got {port}")
        self.server, self.host, self.port = server, host, int(port)
        self.api_key = api_key or None
        self.max_size = int(size_factor * server.limits.max_message_bytes)
        self.reply_timeout_s = float(reply_timeout_s)
        self._ids = itertools.count(1)
        self._conns = itertools.count(1)
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_ev: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.connections = 0

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    # ---------------------------------------------------------------- lifecycle
    def start(self, timeout: float = 10.0) -> "OpenpiEndpoint":
        """Bind and serve on a thread of its own; raises RuntimeError when it cannot listen."""
        try:
            import websockets.asyncio.server  # noqa: F401
        except ImportError:
            raise RuntimeError("the openpi endpoint needs the websockets package (pip install 'websockets>=13', "
                               "part of koopmanflow[server])") from None
        self._thread = threading.Thread(target=self._thread_main, name="kf-openpi-ws", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise RuntimeError(f"the openpi endpoint did not start listening on {self.url} within {timeout:.0f} s")
        if self._error is not None:
            self._thread.join(timeout)
            raise RuntimeError(f"the openpi endpoint cannot listen on {self.url}: {self._error}")
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Close the listener and every connection (close code 1001), then end the thread. Idempotent."""
        loop, ev = self._loop, self._stop_ev
        if loop is not None and ev is not None:
            try:
                loop.call_soon_threadsafe(ev.set)
            except RuntimeError:  # already closed
                pass
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def __enter__(self) -> "OpenpiEndpoint":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _thread_main(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._main())
        except BaseException as e:  # before listening: start() raises it; after: the log says it
            if self._ready.is_set():
                log.error("the openpi endpoint on %s failed: %s", self.url, traceback.format_exc())
            self._error = self._error or e
            self._ready.set()
        finally:
            self._loop = None
            loop.close()

    async def _main(self) -> None:
        from websockets.asyncio.server import serve

        self._stop_ev = asyncio.Event()
        try:
            ws_server = await serve(self._handler, self.host, self.port, compression=None, max_size=self.max_size,
                                    max_queue=2, process_request=self._process_request,
                                    logger=logging.getLogger("koopmanflow.server.openpi.ws"))
        except OSError as e:
            self._error = e
            self._ready.set()
            return
        self.port = ws_server.sockets[0].getsockname()[1]
        self._ready.set()
        await self._stop_ev.wait()
        ws_server.close()
        await ws_server.wait_closed()

    # ---------------------------------------------------------------- handshake: health check and api key
    def _process_request(self, connection, request):
        if request.path == "/healthz":  # as openpi's server: a plain HTTP check that needs no key
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.api_key is None:
            return None
        given = request.headers.get_all("Authorization")
        if len(given) != 1:
            why = ("this server needs an api key: send the header 'Authorization: Api-Key <key>' "
                   "(openpi_client WebsocketClientPolicy(host, port, api_key=KEY); kf-serve --openpi-api-key)"
                   if not given else "send exactly one Authorization header")
        else:
            scheme, _, token = given[0].strip().partition(" ")
            ok = scheme.lower() in ("api-key", "bearer") and hmac.compare_digest(
                token.strip().encode("utf-8", "surrogateescape"), self.api_key.encode("utf-8", "surrogateescape"))
            if ok:
                return None
            why = "wrong api key (the Authorization header must be 'Api-Key <the kf-serve --openpi-api-key key>')"
        log.warning("openpi endpoint refused %s: %s", getattr(connection, "remote_address", "?"), why)
        response = connection.respond(http.HTTPStatus.UNAUTHORIZED, why + "\n")
        response.headers["WWW-Authenticate"] = "Api-Key"
        return response

    # ---------------------------------------------------------------- per connection
    def metadata(self) -> dict:
        """The first frame of every connection (``get_server_metadata()``): the served policy's metadata
        (read at connect time, so after a reload it names the new checkpoint) and this endpoint's rules."""
        srv = self.server
        md: PolicyMetadata = srv.meta_policy
        spec = md.obs_spec
        return {
            "server": "koopmanflow kf-serve (openpi websocket endpoint)", "name": md.name,
            "policy_key": srv.keys.base, "replica": srv.replica, "checkpoint": str(md.extra.get("checkpoint", "")),
            "horizon": md.horizon, "action_dim": md.action_dim, "n_obs_steps": md.n_obs_steps,
            "n_action_steps": md.n_action_steps, "default_nfe": md.default_nfe, "num_params": md.num_params,
            "obs_spec": {k: {"shape": list(s.shape), "dtype": s.dtype} for k, s in spec.items()},
            "action_low": None if md.action_low is None else [float(x) for x in md.action_low],
            "action_high": None if md.action_high is None else [float(x) for x in md.action_high],
            "observation_keys": {k: accepted_names(k, spec) for k in spec},
            "request_fields": sorted(REQUEST_FIELDS), "max_message_bytes": self.max_size,
        }

    async def _handler(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        conn = next(self._conns)
        self.connections += 1
        prev_total_ms = None
        try:
            await ws.send(packb(self.metadata()))
            async for message in ws:
                t0 = time.perf_counter()
                try:
                    reply = await self._answer(message, conn)
                except ProtocolError as e:
                    await ws.send(f"[{e.code}] {e.message}"[:4000])  # a text frame: openpi's client raises it
                    continue
                except Exception as e:  # a bug here: this request's error only, the connection serves on
                    log.error("openpi request failed:\n%s", traceback.format_exc())
                    self.server.stats.error(INTERNAL)
                    await ws.send(f"[{INTERNAL}] the openpi endpoint failed on this request ({type(e).__name__}: "
                                  f"{e}); see the server log")
                    continue
                if prev_total_ms is not None:
                    reply["server_timing"]["prev_total_ms"] = prev_total_ms
                await ws.send(packb(reply))
                prev_total_ms = (time.perf_counter() - t0) * 1e3  # as openpi: the previous request's receive-to-sent
        except ConnectionClosed:
            pass
        finally:
            self.connections -= 1

    def _refused(self, e: ProtocolError) -> ProtocolError:
        """Count a request refused before it reached the worker in the server's stats, as the worker would."""
        self.server.stats.arrived()
        self.server.stats.error(e.code)
        return e

    async def _answer(self, message, conn: int) -> dict:
        if isinstance(message, str):
            raise self._refused(ProtocolError(BAD_REQUEST, "got a text frame; send the observation dict as a binary "
                                                           "frame packed with openpi_client.msgpack_numpy"))
        meta = self.server.meta_policy
        try:
            obs, fields, ignored = map_observation(unpackb(message, self.max_size), meta)
        except ProtocolError as e:
            raise self._refused(e) from None
        rid = next(self._ids)
        raw = encode(ActRequest(id=rid, obs=obs, episode=f"openpi-{conn}", step=fields.get("step", 0),
                                nfe=fields.get("nfe"), seed=fields.get("seed")))
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        self.server.submit(raw, _Responder(loop, fut))
        try:
            kind, payload = await asyncio.wait_for(fut, self.reply_timeout_s)
        except asyncio.TimeoutError:
            raise ProtocolError(INTERNAL, f"the server's worker did not answer within {self.reply_timeout_s:.0f} s") from None
        if kind == "dropped":
            raise ProtocolError(INTERNAL, "the server dropped the request without an answer (shutting down?)")
        rep = decode_reply(payload)
        if isinstance(rep, ErrorReply):
            raise rep.to_exception()
        return {
            "actions": np.asarray(rep.actions, np.float32), "energy_inv": np.asarray(rep.energy_inv, np.float32),
            "energy_var": np.asarray(rep.energy_var, np.float32),
            "server_timing": {"infer_ms": rep.infer_ms, "queue_ms": rep.queue_ms, "total_ms": rep.total_ms},
            "checkpoint": rep.checkpoint, "replica": rep.replica, "batch": rep.batch, "nfe": rep.nfe,
            "ignored_keys": ignored,
        }


def describe(endpoint: OpenpiEndpoint) -> str:
    """kf-serve's line about the endpoint."""
    key = "api key required" if endpoint.api_key else "no api key (anyone who reaches the port is served)"
    return (f"kf-serve: openpi websocket endpoint on {endpoint.url} ({key}; messages <= {endpoint.max_size} B)")


__all__ = ["OpenpiEndpoint", "packb", "unpackb", "spec_key_for", "accepted_names", "map_observation",
           "REQUEST_FIELDS", "PREFIXES", "describe"]
