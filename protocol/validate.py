"""Check an act request's observations against the policy's spec (keys, dtype, shape, finiteness).

The server runs it once for every request, whatever front end it came in through, before the request
is queued for a batch, so a bad request costs one error reply and never reaches the model. A front end
that names observations its own way (the openpi endpoint) reports errors through an :class:`ObsWording`
of its own (its words, and which of several errors comes first); the checks are the same.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from .errors import BAD_REQUEST, BAD_SHAPE, NON_FINITE, ProtocolError
from .messages import ActRequest
from .policy import ArraySpec, PolicyMetadata


class ObsWording:
    """How validation reports a bad observation: the words of each error, and which of several errors
    comes first. This one is the Zenoh wire's: keys by spec key, in spec order, each key's finiteness
    checked with it."""

    finite_last = False
    """True: the dtype and shape of every key first, then finiteness (in spec order)."""

    def order(self, obs: Mapping[str, np.ndarray], spec: Mapping[str, ArraySpec]):
        """The keys in the order they are checked."""
        return spec

    def not_array(self, key: str, a, spec: ArraySpec, n_obs_steps: int) -> tuple[str, str]:
        """(code, message) of a value that is no ndarray (a decoded wire request has none)."""
        return BAD_REQUEST, f"obs[{key!r}] must be an ndarray (msgpack ext type 1), got {type(a).__name__}"

    def dtype(self, key: str, a: np.ndarray, spec: ArraySpec, n_obs_steps: int) -> str:
        return f"obs[{key!r}] has dtype {a.dtype.name}, the policy expects {spec.dtype}; cast it before sending"

    def shape(self, key: str, a: np.ndarray, spec: ArraySpec, n_obs_steps: int) -> str:
        n = n_obs_steps
        return (f"obs[{key!r}] has shape {list(a.shape)}, expected {[n, *spec.shape]} "
                f"(n_obs_steps={n} stacked observations of shape {list(spec.shape)})")


WIRE_WORDING = ObsWording()


def validate_obs(req: ActRequest, meta: PolicyMetadata, wording: ObsWording | None = None) -> dict[str, np.ndarray]:
    """Return the request's observations shaped ``(n_obs_steps, *shape)``, or raise ProtocolError.

    A request may drop the time axis when the policy takes a single observation (n_obs_steps 1).
    """
    return check_obs(req.obs, meta, req.id, wording)


def check_obs(obs: Mapping[str, np.ndarray], meta: PolicyMetadata, request_id: int | str | None = None,
              wording: ObsWording | None = None, *, finite: bool = True) -> dict[str, np.ndarray]:
    """:func:`validate_obs` on a bare observation dict; ``finite`` False skips the NaN / inf check."""
    words = wording or WIRE_WORDING
    spec = meta.obs_spec
    if obs.keys() != spec.keys():
        missing = sorted(set(spec) - set(obs))
        extra = sorted(set(obs) - set(spec))
        raise ProtocolError(
            BAD_SHAPE,
            f"observation keys {sorted(obs)} do not match the policy's {sorted(spec)} "
            f"(missing {missing}, unexpected {extra}); send exactly the keys of the meta obs_spec",
            request_id,
        )
    n = meta.n_obs_steps
    out = {}
    for k in words.order(obs, spec):
        a, s = obs[k], spec[k]
        if not isinstance(a, np.ndarray):
            code, message = words.not_array(k, a, s, n)
            raise ProtocolError(code, message, request_id)
        if a.dtype != s.np_dtype:
            raise ProtocolError(BAD_SHAPE, words.dtype(k, a, s, n), request_id)
        if a.shape != (n, *s.shape):
            if n == 1 and a.shape == s.shape:
                a = a[None]
            else:
                raise ProtocolError(BAD_SHAPE, words.shape(k, a, s, n), request_id)
        if finite and not words.finite_last:
            _check_finite(k, a, request_id)
        out[k] = a
    if finite and words.finite_last:
        for k in spec:
            _check_finite(k, out[k], request_id)
    return {k: out[k] for k in spec}  # in spec order, whatever order they were checked in


def _check_finite(k: str, a: np.ndarray, request_id) -> None:
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        bad = np.flatnonzero(~np.isfinite(a.reshape(-1)))
        raise ProtocolError(
            NON_FINITE,
            f"obs[{k!r}] has {bad.size} NaN/inf values (first at flat index {int(bad[0])}); "
            "check the sensor or the env before sending",
            request_id,
        )
