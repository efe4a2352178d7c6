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

Three modules: the msgpack-numpy codec (server/openpi_codec.py: :func:`packb`, :func:`unpackb`), the
observation key mapping (server/openpi_keys.py: :func:`spec_key_for`, :func:`map_keys`, ...) and this
endpoint. Every request is mapped to a typed ActRequest and handed to the PolicyServer's batching core
(``PolicyServer.submit``), which validates it (dtype and shape errors worded in the request's own key
names) and batches it with the Zenoh requests: shared batches, limits, stats and reloads. The endpoint's
asyncio loop runs on its own thread; the worker's typed answer comes back through
``loop.call_soon_threadsafe``, so the worker never waits on a websocket.
"""

from __future__ import annotations

import asyncio
import hmac
import http
import itertools
import logging
import threading
import time
import traceback

import numpy as np

from koopmanflow.protocol import BAD_REQUEST, INTERNAL, ActReply, ActRequest, ErrorReply, PolicyMetadata, ProtocolError

from .openpi_codec import packb, unpackb
from .openpi_keys import PREFIXES, REQUEST_FIELDS, accepted_names, map_keys, map_observation, spec_key_for

log = logging.getLogger("koopmanflow.server.openpi")


# ------------------------------------------------------------------------------------------ the endpoint
class _Answer:
    """The ``done`` of one request (PolicyServer.submit): hands the typed answer to the waiting coroutine
    through ``loop.call_soon_threadsafe``. Never blocks and never raises (the worker calls it)."""

    __slots__ = ("_loop", "_fut")

    def __init__(self, loop: asyncio.AbstractEventLoop, fut: asyncio.Future):
        self._loop, self._fut = loop, fut

    def __call__(self, rep: ActReply | ErrorReply) -> None:
        fut, self._fut = self._fut, None
        if fut is None:
            return
        try:
            self._loop.call_soon_threadsafe(_resolve, fut, rep)
        except RuntimeError:  # the loop is closed: the endpoint stopped, nobody waits
            pass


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
        """Count a request that never reached submit in the server's stats, as submit counts its refusals."""
        self.server.reject(e)
        return e

    async def _answer(self, message, conn: int) -> dict:
        if isinstance(message, str):
            raise self._refused(ProtocolError(BAD_REQUEST, "got a text frame; send the observation dict as a binary "
                                                           "frame packed with openpi_client.msgpack_numpy"))
        try:
            m = map_keys(unpackb(message, self.max_size), self.server.meta_policy)
        except ProtocolError as e:
            raise self._refused(e) from None
        req = ActRequest(id=next(self._ids), obs=m.obs, episode=f"openpi-{conn}", step=m.fields.get("step", 0),
                         nfe=m.fields.get("nfe"), seed=m.fields.get("seed"))
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        self.server.submit(req, _Answer(loop, fut), wording=m.wording())
        try:
            rep = await asyncio.wait_for(fut, self.reply_timeout_s)
        except asyncio.TimeoutError:
            raise ProtocolError(INTERNAL, f"the server's worker did not answer within {self.reply_timeout_s:.0f} s") from None
        if isinstance(rep, ErrorReply):
            raise rep.to_exception()
        return {  # plain Python values, as ActReply.from_wire gives a Zenoh client
            "actions": np.asarray(rep.actions, np.float32), "energy_inv": np.asarray(rep.energy_inv, np.float32),
            "energy_var": np.asarray(rep.energy_var, np.float32),
            "server_timing": {"infer_ms": float(rep.infer_ms), "queue_ms": float(rep.queue_ms),
                              "total_ms": float(rep.total_ms)},
            "checkpoint": str(rep.checkpoint or ""), "replica": str(rep.replica), "batch": int(rep.batch),
            "nfe": int(rep.nfe), "ignored_keys": m.ignored,
        }


def describe(endpoint: OpenpiEndpoint) -> str:
    """kf-serve's line about the endpoint."""
    key = "api key required" if endpoint.api_key else "no api key (anyone who reaches the port is served)"
    return (f"kf-serve: openpi websocket endpoint on {endpoint.url} ({key}; messages <= {endpoint.max_size} B)")


# packb ... map_observation: re-exported from openpi_codec / openpi_keys, where they live
__all__ = ["OpenpiEndpoint", "describe", "packb", "unpackb", "spec_key_for", "accepted_names", "map_keys",
           "map_observation", "REQUEST_FIELDS", "PREFIXES"]
