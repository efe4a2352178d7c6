"""LocalPolicy over a real (random) checkpoint, served through PolicyServer and PolicyClient."""

import numpy as np
import pytest

pytest.importorskip("torch")

from koopmanflow.client import PolicyClient  # noqa: E402
from koopmanflow.protocol import Policy, TransportSettings  # noqa: E402
from koopmanflow.server.local_policy import LocalPolicy  # noqa: E402

SPEC = {"agent_pos": {"shape": [7], "dtype": "float32"}, "point_cloud": {"shape": [64, 3], "dtype": "float32"}}


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    from koopmanflow.policy.runtime import make_random_checkpoint
    return make_random_checkpoint(tmp_path_factory.mktemp("ck") / "tiny", obs_spec=SPEC, action_dim=3, config="tiny",
                                  name="tiny-test", action_low=[-1, -2, -3], action_high=[1, 2, 3])


def test_metadata_and_batched_infer(ckpt):
    p = LocalPolicy.load(ckpt, nfe=2)
    assert isinstance(p, Policy)
    md = p.metadata
    assert md.name == "tiny-test" and md.action_dim == 3 and md.default_nfe == 2 and md.num_params > 0
    assert md.action_low == (-1, -2, -3) and md.obs_spec["point_cloud"].shape == (64, 3)
    n = md.n_obs_steps
    obs = {"agent_pos": np.zeros((3, n, 7), np.float32), "point_cloud": np.zeros((3, n, 64, 3), np.float32)}
    out = p.infer(obs, seeds=[1, 1, 2])
    assert out["actions"].shape == (3, md.horizon, 3) and out["energy_inv"].shape == (3, md.horizon)
    np.testing.assert_allclose(out["actions"][0], out["actions"][1])  # same seed, same obs: same chunk


def test_served_checkpoint_answers_a_client(ckpt, serve_dummy):
    p = LocalPolicy.load(ckpt)
    server, ep = serve_dummy(p)
    with PolicyClient.connect(settings=TransportSettings(connect=[ep], listen=[])) as c:
        md = c.metadata
        assert c.keys.policy == "tiny-test" and md == p.metadata
        # the frozen masks per HKFFN layer reach the client in the meta (kf-serve's, over Zenoh)
        mask = md.extra["freq_masks"]["readout"]
        assert mask["mask"] == md.extra["freq_mask"] and set(mask) >= {"bins_kept", "bins_variant", "variant_empty"}
        obs = {"agent_pos": np.zeros((md.n_obs_steps, 7), np.float32),
               "point_cloud": np.zeros((md.n_obs_steps, 64, 3), np.float32)}
        a = c.act(obs, seed=3)
        b = c.act(obs, seed=3)
        assert a.actions.shape == (md.horizon, 3) and np.isfinite(a.actions).all()
        np.testing.assert_allclose(a.actions, b.actions)
        assert a.infer_ms > 0 and a.rtt_ms >= a.total_ms
