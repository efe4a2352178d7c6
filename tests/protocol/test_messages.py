"""Message parsing: versions first, then types, then fields; and observation validation codes."""

import numpy as np
import pytest

from koopmanflow.protocol import (BAD_REQUEST, BAD_SHAPE, NON_FINITE, PROTOCOL_VERSION, VERSION, ActReply, ActRequest,
                                  ArraySpec, ErrorReply, Meta, PolicyMetadata, ProtocolError, decode_meta,
                                  decode_reply, decode_request, encode, packb)
from koopmanflow.protocol.validate import validate_obs

META = PolicyMetadata(name="p", obs_spec={"agent_pos": ArraySpec((4,)), "point_cloud": ArraySpec((8, 3))},
                      action_dim=2, horizon=6, n_obs_steps=2, n_action_steps=3)


def obs(n=2, dtype=np.float32):
    return {"agent_pos": np.ones((n, 4), dtype), "point_cloud": np.zeros((n, 8, 3), dtype)}


def test_request_round_trip():
    req = ActRequest(id="r-1", obs=obs(), episode=7, step=12, nfe=2, seed=3, recording="rec")
    back = decode_request(encode(req))
    assert (back.id, back.episode, back.step, back.nfe, back.seed, back.recording) == ("r-1", 7, 12, 2, 3, "rec")
    np.testing.assert_array_equal(back.obs["point_cloud"], req.obs["point_cloud"])


def test_reply_meta_and_error_round_trip():
    rep = ActReply(id=5, actions=np.ones((6, 2), np.float32), energy_inv=np.zeros(6, np.float32),
                   energy_var=np.ones(6, np.float32), queue_ms=0.1, infer_ms=2.0, total_ms=2.5, replica="ab", batch=3)
    back = decode_reply(encode(rep))
    assert isinstance(back, ActReply) and back.batch == 3 and back.infer_ms == 2.0 and back.actions.shape == (6, 2)
    err = decode_reply(encode(ErrorReply(code=BAD_SHAPE, message="m", id=5, replica="ab")))
    assert isinstance(err, ErrorReply) and err.code == BAD_SHAPE and err.id == 5
    m = decode_meta(encode(Meta(policy=META, replica="ab", max_batch=4)))
    assert m.policy == META and m.max_batch == 4


@pytest.mark.parametrize("msg,code", [
    ({"v": PROTOCOL_VERSION + 1, "type": "act", "id": 1, "obs": {}}, VERSION),
    ({"v": 0, "type": "act", "id": 1}, VERSION),
    ({"type": "act", "id": 1, "obs": obs()}, BAD_REQUEST),
    ({"v": PROTOCOL_VERSION, "type": "meta", "id": 1, "obs": obs()}, BAD_REQUEST),
    ({"v": PROTOCOL_VERSION, "type": "act", "obs": obs()}, BAD_REQUEST),  # no id
    ({"v": PROTOCOL_VERSION, "type": "act", "id": [1], "obs": obs()}, BAD_REQUEST),
    ({"v": PROTOCOL_VERSION, "type": "act", "id": 1, "obs": {"agent_pos": [1, 2]}}, BAD_REQUEST),
    ({"v": PROTOCOL_VERSION, "type": "act", "id": 1, "obs": obs(), "nfe": 0}, BAD_REQUEST),
    ({"v": PROTOCOL_VERSION, "type": "act", "id": 1, "obs": obs(), "nfe": 1000}, BAD_REQUEST),
    ({"v": PROTOCOL_VERSION, "type": "act", "id": 1, "obs": obs(), "seed": -1}, BAD_REQUEST),
    ({"v": PROTOCOL_VERSION, "type": "act", "id": 1, "obs": obs(), "step": "x"}, BAD_REQUEST),
    ([1, 2, 3], BAD_REQUEST),
])
def test_bad_requests_get_their_code(msg, code):
    with pytest.raises(ProtocolError) as ei:
        decode_request(packb(msg))
    assert ei.value.code == code


def test_version_error_says_what_to_do():
    with pytest.raises(ProtocolError) as ei:
        decode_request(packb({"v": 99, "type": "act", "id": 4}))
    assert "99" in ei.value.message and "matching" in ei.value.message and ei.value.request_id == 4


@pytest.mark.parametrize("change,code", [
    (lambda o: o.update(agent_pos=o["agent_pos"].astype(np.float64)), BAD_SHAPE),
    (lambda o: o.update(agent_pos=np.ones((2, 5), np.float32)), BAD_SHAPE),
    (lambda o: o.update(point_cloud=np.ones((1, 8, 3), np.float32)), BAD_SHAPE),
    (lambda o: o.pop("point_cloud"), BAD_SHAPE),
    (lambda o: o.update(extra=np.ones(1, np.float32)), BAD_SHAPE),
    (lambda o: o["point_cloud"].__setitem__((1, 3, 2), np.nan), NON_FINITE),
    (lambda o: o["agent_pos"].__setitem__((0, 0), -np.inf), NON_FINITE),
])
def test_validate_obs_codes(change, code):
    o = obs()
    change(o)
    with pytest.raises(ProtocolError) as ei:
        validate_obs(ActRequest(id=1, obs=o), META)
    assert ei.value.code == code and ei.value.request_id == 1


def test_validate_accepts_single_observation_without_time_axis_when_n_obs_steps_is_1():
    md = PolicyMetadata(name="p", obs_spec={"agent_pos": ArraySpec((4,))}, action_dim=2, horizon=6)
    out = validate_obs(ActRequest(id=1, obs={"agent_pos": np.ones(4, np.float32)}), md)
    assert out["agent_pos"].shape == (1, 4)
    with pytest.raises(ProtocolError):
        validate_obs(ActRequest(id=1, obs={"agent_pos": np.ones(4, np.float32)}), META.__class__(
            name="p", obs_spec={"agent_pos": ArraySpec((4,))}, action_dim=2, horizon=6, n_obs_steps=2))
