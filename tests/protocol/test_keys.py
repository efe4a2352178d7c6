import pytest

from koopmanflow.protocol import PolicyKeys, TransportSettings, new_replica_id, parse_policy_key


def test_key_expressions():
    k = PolicyKeys(policy="bucket", prefix="lab/kf")
    r = new_replica_id()
    assert k.meta == "lab/kf/bucket/meta"
    assert k.act(r) == f"lab/kf/bucket/act/{r}" and k.stats(r) == f"lab/kf/bucket/stats/{r}"
    assert k.alive_any == "lab/kf/bucket/alive/*" and k.replica_of(k.alive(r)) == r
    assert k.replica_of("lab/kf/other/alive/x") is None


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "sp ace", "**"])
def test_bad_key_chunks_are_refused(bad):
    with pytest.raises(ValueError):
        PolicyKeys(policy=bad)


def test_parse_policy_key():
    assert parse_policy_key("kf/bucket") == (PolicyKeys("bucket", "kf"), None)
    assert parse_policy_key("a/b/bucket/act/r1") == (PolicyKeys("bucket", "a/b"), "r1")
    with pytest.raises(ValueError, match="prefix"):
        parse_policy_key("bucket")


def test_transport_settings():
    items = dict(TransportSettings(connect=["tcp/127.0.0.1:1"], listen=[], low_latency=True).json5_items())
    assert items["scouting/multicast/enabled"] == "false" and items["listen/endpoints"] == "[]"
    assert items["transport/unicast/qos/enabled"] == "false"
    with pytest.raises(ValueError, match="router"):
        TransportSettings(mode="client")
    with pytest.raises(ValueError):
        TransportSettings(connect=["127.0.0.1:7447"])


def test_the_idle_link_config_sets_the_lease_on_a_session():
    import json
    from pathlib import Path

    from koopmanflow.protocol import TransportSettings
    from koopmanflow.protocol.session import zenoh_config

    f = Path(__file__).resolve().parents[2] / "docs" / "zenoh" / "idle-link.json5"
    cfg = zenoh_config(TransportSettings(connect=["tcp/127.0.0.1:7447"], listen=[], config_file=str(f)))
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == 2000
    assert json.loads(cfg.get_json("transport/link/tx/keep_alive")) == 4
