"""koopmanflow: the KoopmanFlow policy server.

The subpackages live in the repository's top-level folders (see pyproject.toml):
``koopmanflow.protocol`` (protocol/), ``koopmanflow.client`` (client/), ``koopmanflow.server``
(server/), ``koopmanflow.policy`` (policy/), ``koopmanflow.envs`` (envs/).
"""

__version__ = "0.1.0"


class KoopmanflowError(Exception):
    """Base of the errors the commands report as one line (a bad checkpoint, config, dataset or
    handshake); each also derives from the builtin it always was (ValueError, RuntimeError)."""
