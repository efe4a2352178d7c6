"""Free loopback endpoints for tests (a module with a unique name, importable from any test file)."""

from koopmanflow.protocol.transport import free_port


def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"
