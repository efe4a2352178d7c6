"""PolicyServer.submit, the typed batching core both front ends share: a typed ActRequest in, the typed
ActReply or ErrorReply out through ``done``, exactly once, and the server serving on after a bad one."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from koopmanflow.protocol import (BAD_REQUEST, BAD_SHAPE, INTERNAL, NON_FINITE, OVERLOADED, TOO_LARGE, ActReply,
                                  ActRequest, ErrorReply)
from koopmanflow.protocol.validate import ObsWording
from tests.client.dummy_server import DummyPolicy, dummy_obs


class Answers:
    """A ``done`` that records every call (and from which thread), with a wait for the n-th."""

    def __init__(self):
        self.got: list = []
        self.threads: list[str] = []
        self._cv = threading.Condition()

    def __call__(self, rep) -> None:
        with self._cv:
            self.got.append(rep)
            self.threads.append(threading.current_thread().name)
            self._cv.notify_all()

    def wait(self, n: int = 1, timeout: float = 10.0) -> list:
        with self._cv:
            assert self._cv.wait_for(lambda: len(self.got) >= n, timeout), self.got
        return self.got


def test_a_typed_request_gets_a_typed_reply_and_a_bad_one_a_typed_error(serve_dummy):
    server, _ = serve_dummy(DummyPolicy())
    ok = Answers()
    server.submit(ActRequest(id=1, obs=dummy_obs(0.5), episode="e", step=3), ok)
    (rep,) = ok.wait()
    assert isinstance(rep, ActReply) and rep.id == 1 and rep.replica == server.replica
    assert rep.actions.shape == (8, 3) and rep.actions.dtype == np.float32
    np.testing.assert_allclose(rep.actions[:, 0], 0.5 + 0.01 * np.arange(8), rtol=1e-6)
    assert rep.energy_inv.shape == rep.energy_var.shape == (8,) and rep.batch == 1 and rep.nfe == 1
    assert rep.episode == "e" and rep.step == 3 and rep.total_ms >= rep.queue_ms >= 0
    assert ok.threads == [f"kf-worker-{server.replica}"]  # answered by the worker

    bad = Answers()  # refused in submit itself, before it is queued: answered on the caller's thread
    server.submit(ActRequest(id=2, obs={**dummy_obs(0.5), "agent_pos": np.zeros((2, 5), np.float32)}), bad)
    (err,) = bad.got
    assert isinstance(err, ErrorReply) and err.code == BAD_SHAPE and err.id == 2 and err.replica == server.replica
    assert "obs['agent_pos'] has shape [2, 5], expected [1, 5]" in err.message
    assert bad.threads == [threading.current_thread().name]

    after = Answers()  # the server serves on
    server.submit(ActRequest(id=3, obs=dummy_obs(0.25)), after)
    assert isinstance(after.wait()[0], ActReply) and after.got[0].id == 3
    snap = server.stats.snapshot()
    assert snap["received"] == 3 and snap["ok"] == 2 and snap["errors"][BAD_SHAPE] == sum(snap["errors"].values()) == 1
    assert len(ok.got) == len(bad.got) == len(after.got) == 1  # each done called exactly once


def test_every_refusal_is_a_typed_error_through_done(serve_dummy):
    server, _ = serve_dummy(DummyPolicy())
    nan = dummy_obs(0.0)
    nan["point_cloud"][0, 3, 1] = np.nan
    cases = {
        "non_finite": (ActRequest(id=10, obs=nan), {}, NON_FINITE),
        "missing key": (ActRequest(id=11, obs={"agent_pos": np.zeros((1, 5), np.float32)}), {}, BAD_SHAPE),
        "wrong dtype": (ActRequest(id=12, obs={**dummy_obs(0.0), "agent_pos": np.zeros((1, 5))}), {}, BAD_SHAPE),
        "not arrays": (ActRequest(id=13, obs={"agent_pos": [0.0] * 5, "point_cloud": None}), {}, BAD_REQUEST),
        "bad prefix": (ActRequest(id=14, obs=dummy_obs(0.0), prefix=np.zeros((8, 3), np.float32)), {}, BAD_SHAPE),
        "too large": (ActRequest(id=15, obs=dummy_obs(0.0)), {"nbytes": server.limits.max_message_bytes + 1},
                      TOO_LARGE),
        "model failure": (ActRequest(id=16, obs=dummy_obs(777.0)), {}, INTERNAL),  # from the worker
    }
    for name, (req, kw, code) in cases.items():
        done = Answers()
        server.submit(req, done, **kw)
        (rep,) = done.wait()
        assert isinstance(rep, ErrorReply) and rep.code == code and rep.message, (name, rep)
    ok = Answers()
    server.submit(ActRequest(id=17, obs=dummy_obs(1.0)), ok)
    assert isinstance(ok.wait()[0], ActReply)
    snap = server.stats.snapshot()
    assert snap["received"] == len(cases) + 1 and snap["ok"] == 1 and sum(snap["errors"].values()) == len(cases)


def test_a_front_end_words_dtype_and_shape_errors_its_own_way(serve_dummy):
    class Words(ObsWording):
        def shape(self, key, a, spec, n_obs_steps):
            return f"my {key} is {list(a.shape)}"

    server, _ = serve_dummy(DummyPolicy())
    done = Answers()
    server.submit(ActRequest(id=1, obs={**dummy_obs(0.0), "point_cloud": np.zeros((1, 4, 3), np.float32)}), done,
                  wording=Words())
    assert done.got[0].code == BAD_SHAPE and done.got[0].message == "my point_cloud is [1, 4, 3]"


def test_typed_requests_share_batches_and_a_failing_done_does_not_stop_the_worker(serve_dummy):
    policy = DummyPolicy(delay_s=0.1)
    server, _ = serve_dummy(policy, max_batch=16)

    def broken(rep):
        raise RuntimeError("the front end is gone")

    server.submit(ActRequest(id=0, obs=dummy_obs(9.0)), broken)
    for _ in range(1000):  # until the worker has it in the model, alone
        if policy.calls:
            break
        time.sleep(0.002)
    answers = [Answers() for _ in range(5)]
    for i, a in enumerate(answers):  # queued while the first is in the model: one batch
        server.submit(ActRequest(id=i + 1, obs=dummy_obs(float(i))), a)
    reps = [a.wait()[0] for a in answers]
    assert [r.id for r in reps] == [1, 2, 3, 4, 5] and all(isinstance(r, ActReply) for r in reps)
    assert [float(r.actions[0, 0]) for r in reps] == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert policy.calls == [1, 5] and {r.batch for r in reps} == {5}
    assert server.stats.snapshot()["ok"] == 5  # the reply that failed is not counted as sent
    assert server._queued_bytes == 0


def test_submit_after_stop_is_refused_not_left_hanging(serve_dummy):
    server, _ = serve_dummy(DummyPolicy())
    server.stop()
    done = Answers()
    server.submit(ActRequest(id=1, obs=dummy_obs(0.0)), done)
    assert done.got[0].code == OVERLOADED and "shutting down" in done.got[0].message


@pytest.mark.parametrize("n_obs_steps", [1, 2])
def test_the_time_axis_is_optional_only_for_a_single_observation(serve_dummy, n_obs_steps):
    server, _ = serve_dummy(DummyPolicy(n_obs_steps=n_obs_steps))
    flat = {"agent_pos": np.full(5, 0.5, np.float32), "point_cloud": np.zeros((16, 3), np.float32)}
    done = Answers()
    server.submit(ActRequest(id=1, obs=flat), done)
    rep = done.wait()[0]
    assert isinstance(rep, ActReply) if n_obs_steps == 1 else rep.code == BAD_SHAPE


def test_a_request_that_never_was_bytes_is_held_to_the_size_of_its_zenoh_encoding(serve_dummy):
    from koopmanflow.protocol import Limits, encode
    from koopmanflow.protocol.codec import encoded_size

    req = ActRequest(id=123456, obs=dummy_obs(0.5), episode="openpi-1", step=7, seed=3,
                     prefix=np.zeros((2, 3), np.float32))
    size = len(encode(req))
    assert encoded_size(req.to_wire()) == size  # computed without copying the arrays
    for limit, ok in ((size, True), (size - 1, False)):
        server, _ = serve_dummy(DummyPolicy(), limits=Limits(max_message_bytes=limit), name=f"l{limit}")
        done = Answers()
        server.submit(req, done)
        rep = done.wait()[0]
        assert isinstance(rep, ActReply) if ok else (rep.code == TOO_LARGE and f"is {size} bytes" in rep.message)


class _FailingTelemetry:
    def chunk(self, *a, **k):
        raise RuntimeError("the recording's disk is full")


def test_a_batch_that_fails_after_replying_answers_each_request_once(serve_dummy, monkeypatch):
    server, _ = serve_dummy(DummyPolicy())
    server.telemetry = _FailingTelemetry()  # raises after the replies went out
    a = Answers()
    server.submit(ActRequest(id=1, obs=dummy_obs(0.5)), a)
    (rep,) = a.wait()
    assert isinstance(rep, ActReply)
    import koopmanflow.server.policy_server as ps

    def boom(self, policy, meta, ckpt, nfe, items, t_start, _orig=ps.PolicyServer._infer_group):
        _orig(self, policy, meta, ckpt, nfe, items, t_start)  # replies ...
        raise RuntimeError("then fails")  # ... and the worker's fallback must not answer again

    monkeypatch.setattr(ps.PolicyServer, "_infer_group", boom)
    b = Answers()
    server.submit(ActRequest(id=2, obs=dummy_obs(0.5)), b)
    b.wait()
    time.sleep(0.3)
    assert len(b.got) == 1 and isinstance(b.got[0], ActReply)
    assert server.stats.snapshot()["errors"].get(INTERNAL, 0) == 0


def test_a_request_that_races_stop_is_refused_not_left_unanswered(serve_dummy, monkeypatch):
    server, _ = serve_dummy(DummyPolicy())
    import koopmanflow.server.policy_server as ps

    def validate_then_stop(req, meta, wording=None, _orig=ps.validate_obs):
        out = _orig(req, meta, wording)
        threading.Thread(target=server.stop).start()  # stop() begins while this request is in submit
        time.sleep(0.5)
        return out

    monkeypatch.setattr(ps, "validate_obs", validate_then_stop)
    a = Answers()
    server.submit(ActRequest(id=7, obs=dummy_obs(0.5)), a)
    (rep,) = a.wait(timeout=15)
    time.sleep(0.3)
    assert len(a.got) == 1 and isinstance(rep, ErrorReply) and rep.code == OVERLOADED
    assert server._queued_bytes == 0
