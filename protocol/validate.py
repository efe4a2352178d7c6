"""Check an act request's observations against the policy's spec (keys, dtype, shape, finiteness).

Runs on the worker for every request before it joins a batch, so a bad request costs one error
reply and never reaches the model.
"""

from __future__ import annotations

import numpy as np

from .errors import BAD_SHAPE, NON_FINITE, ProtocolError
from .messages import ActRequest
from .policy import PolicyMetadata


def validate_obs(req: ActRequest, meta: PolicyMetadata) -> dict[str, np.ndarray]:
    """Return the request's observations shaped ``(n_obs_steps, *shape)``, or raise ProtocolError.

    A request may drop the time axis when the policy takes a single observation (n_obs_steps 1).
    """
    spec = meta.obs_spec
    if req.obs.keys() != spec.keys():
        missing = sorted(set(spec) - set(req.obs))
        extra = sorted(set(req.obs) - set(spec))
        raise ProtocolError(
            BAD_SHAPE,
            f"observation keys {sorted(req.obs)} do not match the policy's {sorted(spec)} "
            f"(missing {missing}, unexpected {extra}); send exactly the keys of the meta obs_spec",
            req.id,
        )
    n = meta.n_obs_steps
    out = {}
    for k, s in spec.items():
        a = req.obs[k]
        if a.dtype != s.np_dtype:
            raise ProtocolError(
                BAD_SHAPE, f"obs[{k!r}] has dtype {a.dtype.name}, the policy expects {s.dtype}; cast it before sending",
                req.id,
            )
        if a.shape != (n, *s.shape):
            if n == 1 and a.shape == s.shape:
                a = a[None]
            else:
                raise ProtocolError(
                    BAD_SHAPE,
                    f"obs[{k!r}] has shape {list(a.shape)}, expected {[n, *s.shape]} "
                    f"(n_obs_steps={n} stacked observations of shape {list(s.shape)})",
                    req.id,
                )
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            bad = np.flatnonzero(~np.isfinite(a.reshape(-1)))
            raise ProtocolError(
                NON_FINITE,
                f"obs[{k!r}] has {bad.size} NaN/inf values (first at flat index {int(bad[0])}); "
                "check the sensor or the env before sending",
                req.id,
            )
        out[k] = a
    return out
