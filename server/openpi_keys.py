"""openpi observation keys -> the checkpoint's ``obs_spec`` (the openpi endpoint's key mapping).

openpi clients use free-form names; :func:`spec_key_for` maps them: a key equal to a spec key is that
key; ``observation/<key>`` and ``observation.<key>`` are ``<key>``; ``state`` (also
``observation/state``, ``observation.state``) is ``agent_pos`` when the spec has no ``state`` of its
own. Keys that map to no spec key are ignored (openpi clients send prompts and camera images a
KoopmanFlow checkpoint does not take) and listed in the reply's ``ignored_keys``; a misspelt needed key
still fails, as that spec key is then missing. The optional request fields ``nfe``, ``seed`` and
``step`` (integers) may be given in the same dict.

:func:`map_keys` does the mapping only; the values' type, dtype and shape are checked by the server's one
validation (``PolicyServer.submit``), worded by :class:`OpenpiWording` in the request's own key names.
:func:`map_observation` is both in one call.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from koopmanflow.protocol import BAD_REQUEST, BAD_SHAPE, MAX_NFE, ArraySpec, PolicyMetadata, ProtocolError
from koopmanflow.protocol.validate import ObsWording, check_obs

_INT64_MAX = 2**63 - 1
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


def _expected(s: ArraySpec, n: int) -> str:
    alt = f" or {list(s.shape)}" if n == 1 else ""
    return f"{s.dtype} of shape {[n, *s.shape]}{alt} (n_obs_steps={n} stacked observations of shape {list(s.shape)})"


class OpenpiWording(ObsWording):
    """Errors naming the key the client sent (``source``: spec key -> that key); every key's type, dtype
    and shape is checked in the request's key order before any finiteness."""

    finite_last = True

    def __init__(self, source: dict[str, str]):
        self.source = source

    def _name(self, k: str) -> str:
        src = self.source.get(k, k)
        return repr(k) if src == k else f"{src!r} (the policy's {k!r})"

    def order(self, obs, spec):
        return obs

    def not_array(self, key: str, a, spec: ArraySpec, n_obs_steps: int) -> tuple[str, str]:
        return BAD_SHAPE, (f"{self._name(key)} must be a numpy array, got {type(a).__name__}; expected "
                           f"{_expected(spec, n_obs_steps)}")

    def dtype(self, key: str, a: np.ndarray, spec: ArraySpec, n_obs_steps: int) -> str:
        return (f"{self._name(key)} has dtype {a.dtype.name}, expected {_expected(spec, n_obs_steps)}; cast it "
                f"with .astype(np.{spec.dtype}) before sending")

    def shape(self, key: str, a: np.ndarray, spec: ArraySpec, n_obs_steps: int) -> str:
        return f"{self._name(key)} has shape {list(a.shape)}, expected {_expected(spec, n_obs_steps)}"


class Mapped(NamedTuple):
    """An openpi request with its keys mapped: obs by spec key, request fields, ignored keys, and the
    key each spec key came as."""

    obs: dict[str, np.ndarray]
    fields: dict[str, int]
    ignored: list[str]
    source: dict[str, str]

    def wording(self) -> OpenpiWording:
        return OpenpiWording(self.source)


def map_keys(msg: Any, meta: PolicyMetadata) -> Mapped:
    """An openpi request dict -> :class:`Mapped`; raises ProtocolError (bad_request: not a dict, bad
    field; bad_shape: a spec key missing or twice). The values' type, dtype and shape are left to the
    server's validation, worded by ``Mapped.wording()``."""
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
    n = meta.n_obs_steps
    missing = [k for k in spec if k not in obs]
    if missing:
        need = "; ".join(f"{k!r} ({_expected(spec[k], n)}), sent as any of {accepted_names(k, spec)}" for k in missing)
        raise ProtocolError(BAD_SHAPE, f"missing observation {need}. Got keys {sorted(map(str, msg))[:20]}"
                                       f"{f', of which ignored {ignored[:20]}' if ignored else ''}")
    return Mapped(obs, fields, ignored, source)


def map_observation(msg: Any, meta: PolicyMetadata) -> tuple[dict[str, np.ndarray], dict[str, int], list[str]]:
    """:func:`map_keys` and the dtype and shape check in one: (obs by spec key, request fields, ignored
    keys); raises ProtocolError (bad_request: not a dict, bad field; bad_shape: a spec key missing or
    twice, a wrong dtype or shape) saying what was wrong and what the policy expects."""
    m = map_keys(msg, meta)
    check_obs(m.obs, meta, wording=m.wording(), finite=False)
    return m.obs, m.fields, m.ignored


__all__ = ["PREFIXES", "STATE_ALIAS", "REQUEST_FIELDS", "spec_key_for", "accepted_names", "OpenpiWording", "Mapped",
           "map_keys", "map_observation"]
