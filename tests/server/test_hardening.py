"""Defects an outside client found: each request gets only its own error, non-finite chunks are never
sent as ok, header fields are typed, and nothing listens beyond loopback unless asked."""

import threading

import numpy as np
import pytest
import zenoh
from tests.client.dummy_server import DummyPolicy, dummy_obs

from koopmanflow.protocol.session import zenoh_config
from koopmanflow.protocol import (BAD_REQUEST, PROTOCOL_VERSION, ActReply, ActRequest, ErrorReply, ProtocolError,
                                  decode_reply, decode_request, encode, packb)
from koopmanflow.server.serve import DEFAULT_LISTEN, ServeArgs


def query(session, key, payload: bytes, timeout=5.0):
    replies = list(session.get(key, payload=payload, timeout=timeout))
    assert len(replies) == 1, replies
    r = replies[0]
    return decode_reply((r.ok or r.err).payload.to_bytes())


def act_msg(**fields):
    msg = {"v": PROTOCOL_VERSION, "type": "act", "id": 5, "step": 0, "obs": dummy_obs(0.5)}
    msg.update(fields)
    return packb(msg)


@pytest.mark.parametrize("fields", [{"v": np.array([1, 1])}, {"v": np.zeros(0, np.int64)}, {"v": np.array([1])},
                                    {"type": np.array([1, 2])}, {"type": 3}, {"v": 1.0}])
def test_array_or_mistyped_header_fields_are_bad_requests(fields):
    with pytest.raises(ProtocolError) as e:
        decode_request(act_msg(**fields))
    assert e.value.code == BAD_REQUEST


def test_step_is_required():
    with pytest.raises(ProtocolError) as e:
        decode_request(act_msg(step=None))
    assert e.value.code == BAD_REQUEST and "'step'" in e.value.message
    assert decode_request(act_msg(step=3)).step == 3




def test_a_malformed_request_fails_alone_not_its_batch(serve_dummy, client_session):
    policy = DummyPolicy(delay_s=0.05)
    server, ep = serve_dummy(policy, max_batch=16)
    key = server.keys.act(server.replica)
    sessions = [client_session(ep) for _ in range(5)]
    out = {}

    def good(i):
        out[i] = [query(sessions[i], key, encode(ActRequest(id=i * 100 + k, obs=dummy_obs(float(i)))))
                  for k in range(6)]

    def bad():
        out["bad"] = [query(sessions[4], key, act_msg(v=np.array([1, 2]))) for _ in range(6)]

    ts = [threading.Thread(target=good, args=(i,)) for i in range(4)] + [threading.Thread(target=bad)]
    [t.start() for t in ts]
    [t.join() for t in ts]
    assert max(policy.calls) > 1  # requests were batched together
    for i in range(4):
        assert all(isinstance(r, ActReply) for r in out[i]), out[i]
        assert [r.id for r in out[i]] == [i * 100 + k for k in range(6)]
    assert all(isinstance(r, ErrorReply) and r.code == BAD_REQUEST for r in out["bad"])


class NaNPolicy(DummyPolicy):
    """Answers NaN for a request whose agent_pos is 1e9 (finite but far outside the data)."""

    def infer(self, obs, *, nfe=None, seeds=None):
        out = super().infer(obs, nfe=nfe, seeds=seeds)
        bad = obs["agent_pos"][:, -1, 0] >= 1e9
        out["actions"][bad] = np.nan
        return out


def test_non_finite_chunks_are_an_error_reply_never_ok(serve_dummy, client_session):
    server, ep = serve_dummy(NaNPolicy())
    s = client_session(ep)
    key = server.keys.act(server.replica)
    rep = query(s, key, encode(ActRequest(id=77, obs=dummy_obs(1e9))))
    assert isinstance(rep, ErrorReply) and rep.code == "non_finite_output" and rep.id == 77
    ok = query(s, key, encode(ActRequest(id=78, obs=dummy_obs(0.5))))
    assert isinstance(ok, ActReply) and np.isfinite(ok.actions).all()


def _listen(settings):
    import json
    return json.loads(zenoh_config(settings).get_json("listen/endpoints"))


def test_zenoh_config_without_listen_keeps_to_loopback(tmp_path):
    bare = tmp_path / "bare.json5"
    bare.write_text('{ mode: "peer" }')
    assert _listen(ServeArgs(ckpt="x", zenoh_config=str(bare)).transport()) == [DEFAULT_LISTEN]
    assert _listen(ServeArgs(ckpt="x").transport()) == [DEFAULT_LISTEN]
    named = tmp_path / "named.json5"
    named.write_text('{ listen: { endpoints: ["tcp/127.0.0.1:17999"] } }')
    assert _listen(ServeArgs(ckpt="x", zenoh_config=str(named)).transport()) == ["tcp/127.0.0.1:17999"]
    assert _listen(ServeArgs(ckpt="x", zenoh_config=str(named), listen=["tcp/127.0.0.1:18000"]).transport()) == \
        ["tcp/127.0.0.1:18000"]
    # kf-client listens nowhere; kf-router falls back to loopback too
    from koopmanflow.protocol import TransportSettings
    assert _listen(TransportSettings(connect=["tcp/127.0.0.1:1"], listen=[], config_file=str(bare))) == []
    r = TransportSettings(mode="router", listen=None, config_file=str(bare), fallback_listen=[DEFAULT_LISTEN])
    assert _listen(r) == [DEFAULT_LISTEN]
    assert zenoh.Config().get_json("listen/endpoints") != f'["{DEFAULT_LISTEN}"]'  # the default is wider


# ---------------------------------------------------------------- memory: message size, queue bytes, shared memory
from koopmanflow.protocol import TOO_LARGE  # noqa: E402
from koopmanflow.protocol.policy import request_limit  # noqa: E402


def test_the_default_limit_comes_from_the_policy_spec(serve_dummy, client_session):
    policy = DummyPolicy()
    server, ep = serve_dummy(policy)
    limit = request_limit(policy.metadata)
    assert server.meta.max_message_bytes == limit == 2 * (5 + 16 * 3) * 4 + 64 * 1024
    s = client_session(ep)
    key = server.keys.act(server.replica)
    rep = query(s, key, act_msg(pad=b"x" * (limit + 10)))  # refused from the callback, never queued
    assert isinstance(rep, ErrorReply) and rep.code == TOO_LARGE and str(limit) in rep.message
    assert isinstance(query(s, key, act_msg()), ActReply)
    errors = server.stats.snapshot()["errors"]
    assert errors[TOO_LARGE] == 1 and sum(errors.values()) == 1


def test_policy_client_refuses_an_oversized_request_itself(serve_dummy):
    from koopmanflow.client import PolicyClient
    from koopmanflow.client.chunk import PolicyError
    from koopmanflow.protocol import TransportSettings
    server, ep = serve_dummy(DummyPolicy())
    with PolicyClient.connect("kf/dummy", settings=TransportSettings(connect=[ep], listen=[]), timeout=5.0) as c:
        big = {"agent_pos": np.zeros((1, 5), np.float32), "point_cloud": np.zeros((1, 20000, 3), np.float32)}
        with pytest.raises(PolicyError) as e:
            c.act(big)
        assert e.value.code == TOO_LARGE and "obs_spec" in str(e.value)
    assert server.stats.snapshot()["received"] == 0  # nothing was sent


def test_the_queue_is_bounded_in_bytes(serve_dummy, client_session):
    one = len(act_msg())
    server, ep = serve_dummy(DummyPolicy(delay_s=0.3), max_batch=1, max_queue=64, max_queue_bytes=3 * one)
    key = server.keys.act(server.replica)
    sessions = [client_session(ep) for _ in range(8)]
    out = []
    ts = [threading.Thread(target=lambda s=s: out.append(query(s, key, act_msg(), timeout=10.0))) for s in sessions]
    [t.start() for t in ts]
    [t.join() for t in ts]
    refused = [r for r in out if isinstance(r, ErrorReply)]
    assert refused and all(r.code == "overloaded" and "bytes" in r.message for r in refused)
    assert 3 <= sum(isinstance(r, ActReply) for r in out) <= 5  # at most 3 queued + 1 in the worker (+1 racing)
    assert server.stats.snapshot()["received"] == 8 and server._queued_bytes == 0


def test_zenoh_drops_what_is_far_over_the_limit_before_holding_it():
    """kf-serve sets Zenoh's own reassembly limit to twice its request limit: a message far larger never
    reaches the server (the sender's query times out), one a little larger is answered too_large."""
    from tests.client.loopback import free_port

    from koopmanflow.protocol.session import open_session
    from koopmanflow.protocol import TransportSettings
    from koopmanflow.server.serve import serve
    ep = f"tcp/127.0.0.1:{free_port()}"
    ready, stop, box = threading.Event(), threading.Event(), {}
    args = ServeArgs(ckpt="checkpoints/dexart-bucket-small", listen=[ep], threads=1)
    th = threading.Thread(target=lambda: box.update(final=serve(args, stop, on_ready=lambda s: (box.update(srv=s),
                                                                                                   ready.set()))))
    th.start()
    try:
        assert ready.wait(60)
        srv = box["srv"]
        limit = srv.meta.max_message_bytes
        assert limit == request_limit(srv.meta_policy) < 100_000
        s = open_session(TransportSettings(connect=[ep], listen=[]))
        try:
            key = srv.act_key
            near = list(s.get(key, payload=b"\x00" * int(1.5 * limit), timeout=5.0))
            assert decode_reply(near[0].err.payload.to_bytes()).code == TOO_LARGE
            far = list(s.get(key, payload=b"\x00" * (4 * limit), timeout=1.5))
            assert len(far) == 1 and far[0].err is not None and far[0].err.payload.to_string() == "Timeout"
            assert srv.stats.snapshot()["received"] == 1  # the far one never arrived
        finally:
            s.close()
    finally:
        stop.set()
        th.join(30)
    assert box["final"]["received"] == 1


def _zenoh_shm_files() -> set[str]:
    import os
    return {f for f in os.listdir("/dev/shm") if "zenoh" in f} if os.path.isdir("/dev/shm") else set()


def test_no_shared_memory_segment_per_session(serve_dummy, client_session):
    """With the project's settings no same-host session maps Zenoh's 16 MiB shared-memory pool."""
    import os
    if not os.path.isdir("/dev/shm"):
        pytest.skip("no /dev/shm on this system")
    before = _zenoh_shm_files()
    server, ep = serve_dummy(DummyPolicy())
    key = server.keys.act(server.replica)
    for _ in range(4):
        s = client_session(ep)
        big = {"agent_pos": np.zeros((1, 5), np.float32), "point_cloud": np.ones((1, 16, 3), np.float32)}
        assert isinstance(query(s, key, act_msg(obs=big, pad=b"y" * 20_000)), ActReply)
    assert _zenoh_shm_files() - before == set()
    from koopmanflow.protocol import TransportSettings
    items = dict(TransportSettings(listen=[ep]).json5_items())
    assert items["transport/shared_memory/enabled"] == "false"
    assert dict(TransportSettings(listen=[ep], shared_memory=True).json5_items())["transport/shared_memory/enabled"] == "true"


def test_a_kf_serve_option_is_one_declaration():
    """A field added with cliargs.arg (to ServeArgs or to its ServerConfig section) is a flag: in --help,
    parsed, built into the config; no parser line, no copy in main."""
    import dataclasses

    from koopmanflow.cliargs import arg, build
    from koopmanflow.server.policy_server import ServerConfig
    from koopmanflow.server.serve import build_parser

    @dataclasses.dataclass
    class MoreServer(ServerConfig):
        warm_iters: int = arg(3, help="warm-up passes before serving (a test field)")

    @dataclasses.dataclass
    class MoreArgs(ServeArgs):
        server: MoreServer = dataclasses.field(default_factory=MoreServer)
        canary: str = arg("off", help="a test-only option, to see it reach --help")

    ap = build_parser(MoreArgs)
    text = ap.format_help()
    assert "--canary" in text and "a test-only option" in text and "--warm-iters" in text
    args = build(MoreArgs, ap.parse_args(["--ckpt", "x", "--canary", "on", "--warm-iters", "5", "--max-batch", "4",
                                          "--inject-delay-ms", "20:5", "--listen", "tcp/127.0.0.1:1"]))
    assert args.canary == "on" and args.server.warm_iters == 5 and args.server.max_batch == 4
    assert args.server.inject_delay_ms == (20.0, 5.0) and args.listen == ["tcp/127.0.0.1:1"]
    plain = build(ServeArgs, build_parser().parse_args(["--ckpt", "x"]))
    assert plain.server == ServerConfig() and plain.device == "cpu" and plain.listen is None
