"""koopmanflow.envs: Gymnasium envs (dexart-*, metaworld-*, adroit-*), scripted experts, demo collection.

Importing this package registers every id with Gymnasium (string entry points only: no MuJoCo
import happens until an env is built), so ``gymnasium.make("metaworld-assembly")`` works after
``import koopmanflow.envs``.
"""
import os

# Headless rendering, set once for the whole package: MuJoCo reads MUJOCO_GL at its import, and every
# env here renders depth; a caller's own choice is kept.
os.environ.setdefault("MUJOCO_GL", "egl")

from koopmanflow.envs.registry import ENV_IDS, make_env, register_all  # noqa: E402

register_all()

__all__ = ["ENV_IDS", "make_env"]
