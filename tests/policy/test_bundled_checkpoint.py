"""The bundled checkpoint that `make demo` serves loads (weights verified) and fits dexart-bucket."""

from pathlib import Path

import numpy as np

from koopmanflow.policy.runtime import PolicyRuntime

CKPT = Path(__file__).resolve().parents[2] / "checkpoints" / "dexart-bucket-small"


def test_bundled_checkpoint_loads_and_matches_dexart_bucket():
    rt = PolicyRuntime.load(CKPT)  # checks the weights' SHA-256 and the config
    assert rt.name == "dexart-bucket"
    assert rt.obs_spec == {"agent_pos": {"shape": [30], "dtype": "float32"},
                           "point_cloud": {"shape": [512, 3], "dtype": "float32"}}
    assert rt.action_dim == 30 and rt.horizon == 4 and rt.n_obs_steps == 2
    assert rt.freq_mask == [True, True, False]  # the variant branch has the Nyquist bin to work on
    assert (CKPT / "model.safetensors").stat().st_size < 25 * 2**20
    rng = np.random.default_rng(0)
    obs = {"agent_pos": rng.uniform(-0.5, 0.5, (1, 2, 30)).astype(np.float32),
           "point_cloud": rng.uniform(-0.3, 0.3, (1, 2, 512, 3)).astype(np.float32)}
    out = rt.predict(obs, seeds=[0])
    assert out["actions"].shape == (1, 4, 30) and np.isfinite(out["actions"]).all()
    assert (out["energy_var"] > 0).all()
