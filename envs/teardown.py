"""Close envs that are still open when the interpreter exits.

Why: a ``mujoco.Renderer`` left to the garbage collector at interpreter teardown frees its EGL
context after EGL itself is gone and prints tracebacks. Envs register here once their renderers
exist; an ``atexit`` hook closes the ones still alive (weakly held, so registering never keeps
one alive). The hook is registered on first use, after ``mujoco.egl`` registered its own
``eglTerminate``: atexit runs hooks last-in first-out, so ours runs before EGL goes away.
"""
from __future__ import annotations

import atexit
import weakref

_OPEN: "weakref.WeakSet" = weakref.WeakSet()
_hooked = False


def close_at_exit(env) -> None:
    """Make sure ``env.close()`` runs before the interpreter shuts down, if nobody closed it.

    Call it after the env made its first ``mujoco.Renderer``.
    """
    global _hooked
    if not _hooked:
        atexit.register(_close_all)
        _hooked = True
    _OPEN.add(env)


def _close_all() -> None:
    for env in list(_OPEN):
        try:
            env.close()
        except Exception:  # noqa: BLE001 - best effort at exit; nothing can be reported any more
            pass
