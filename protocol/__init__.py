"""koopmanflow.protocol: the wire shared by server and client (numpy + msgpack only).

Array codec, versioned messages, error codes, key expressions, transport settings and the small
`Policy` interface. Importing it pulls in no torch, no zenoh, no MuJoCo.
"""

from .codec import ALLOWED_DTYPES, DEFAULT_LIMITS, DTYPE_CODES, EXT_NDARRAY, Limits, packb, unpackb
from .errors import (BAD_REQUEST, BAD_SHAPE, ERROR_CODES, INTERNAL, NON_FINITE, NON_FINITE_OUTPUT, OVERLOADED,
                     RELOAD_FAILED, STALE_OBS, TOO_LARGE, UNAUTHORIZED, VERSION, ProtocolError)
from .keys import PolicyKeys, new_replica_id, parse_policy_key
from .messages import (MAX_NFE, PROTOCOL_VERSION, SUPPORTED_VERSIONS, ActReply, ActRequest, ErrorReply, Meta, ReloadReply, ReloadRequest,
                       decode_meta, decode_reply, decode_request, decode_stats, encode, encode_stats)
from .policy import ArraySpec, Policy, PolicyMetadata
from .transport import TransportSettings

__all__ = [
    "ALLOWED_DTYPES", "DEFAULT_LIMITS", "DTYPE_CODES", "EXT_NDARRAY", "Limits", "packb", "unpackb",
    "BAD_REQUEST", "BAD_SHAPE", "ERROR_CODES", "INTERNAL", "NON_FINITE", "NON_FINITE_OUTPUT", "OVERLOADED",
    "TOO_LARGE", "VERSION", "UNAUTHORIZED", "RELOAD_FAILED", "STALE_OBS", "SUPPORTED_VERSIONS", "ProtocolError", "PolicyKeys", "new_replica_id", "parse_policy_key", "MAX_NFE", "PROTOCOL_VERSION",
    "ActReply", "ActRequest", "ErrorReply", "Meta", "ReloadReply", "ReloadRequest", "decode_meta", "decode_reply", "decode_request",
    "decode_stats", "encode", "encode_stats", "ArraySpec", "Policy", "PolicyMetadata", "TransportSettings",
]
