"""Error codes of the wire and the one exception type that carries them.

Every failure a peer can cause is one of a small, closed set of codes, so that a client in any
language can branch on it; the message next to the code is for the person reading the log and says
what was wrong, what was expected and what to do.
"""

from __future__ import annotations

BAD_REQUEST = "bad_request"  # not a message of this protocol (garbage, truncated, wrong field types)
BAD_SHAPE = "bad_shape"  # an observation's keys, shape or dtype do not match the meta spec
NON_FINITE = "non_finite"  # NaN or inf in a float observation
TOO_LARGE = "too_large"  # message or array over the size limits
VERSION = "version"  # the peers speak different protocol versions
OVERLOADED = "overloaded"  # the server's queue is full; retry later or on another replica
INTERNAL = "internal"  # the server failed on a valid request (a bug); the message has the cause
NON_FINITE_OUTPUT = "non_finite_output"  # the policy's chunk for this observation holds NaN or inf: never sent as ok
UNAUTHORIZED = "unauthorized"  # an admin request without the server's admin token
RELOAD_FAILED = "reload_failed"  # the new checkpoint could not be loaded or has another spec; the old one serves on
STALE_OBS = "stale_obs"  # the observation would be older than max_obs_age when its chunk went out: no actions sent

ERROR_CODES = (BAD_REQUEST, BAD_SHAPE, NON_FINITE, TOO_LARGE, VERSION, OVERLOADED, INTERNAL, NON_FINITE_OUTPUT,
               UNAUTHORIZED, RELOAD_FAILED, STALE_OBS)


class ProtocolError(Exception):
    """A request or reply that breaks the protocol, with its wire error code.

    Raised by the codec and the message parsers; the server turns it into an error reply, the
    client raises it to its caller (as :class:`koopmanflow.client.PolicyError`).
    """

    def __init__(self, code: str, message: str, request_id: int | str | None = None):
        if code not in ERROR_CODES:
            raise ValueError(f"unknown error code {code!r}; expected one of {ERROR_CODES}")
        super().__init__(f"[{code}] {message}")
        self.code = code
        self.message = message
        self.request_id = request_id
