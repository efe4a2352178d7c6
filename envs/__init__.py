"""koopmanflow.envs: Gymnasium envs (dexart-*, metaworld-*, adroit-*), scripted experts, demo collection.

Importing this package registers every id with Gymnasium (string entry points only: no MuJoCo
import happens until an env is built), so ``gymnasium.make("metaworld-assembly")`` works after
``import koopmanflow.envs``.
"""
from koopmanflow.envs.registry import ENV_IDS, make_env, register_all

register_all()

__all__ = ["ENV_IDS", "make_env"]
