"""`PolicyEnv`: any Gymnasium env (sim or a robot adapter) driven by a served policy.

    env = PolicyEnv(make_env("dexart-bucket"), PolicyClient.connect("kf/bucket"))
    obs, info = env.reset(seed=0)
    while True:
        obs, reward, terminated, truncated, info = env.step()   # the policy picks the action
        if terminated or truncated:
            break

Inside: the last n_obs_steps observations are stacked, a ChunkExecutor runs the receding-horizon
schedule, and every action is finite and clipped to the env's action space before it reaches the
env. ``info["policy"]`` says whether the step was held by the watchdog.
"""

from __future__ import annotations

import uuid

import gymnasium
import numpy as np

from .chunk import ChunkSource
from .executor import ChunkExecutor
from .obs_stack import ObsStack, check_env_spec


class PolicyEnv(gymnasium.Wrapper):
    def __init__(self, env: gymnasium.Env, source: ChunkSource, *, prefetch: int = 0, timeout: float = 1.0,
                 nfe: int | None = None, recording: str | None = None, safe_action: np.ndarray | None = None):
        super().__init__(env)
        meta = source.metadata
        check_env_spec(env.observation_space, env.action_space, meta)
        low = np.asarray(env.action_space.low, np.float32)
        high = np.asarray(env.action_space.high, np.float32)
        self.source = source
        self.executor = ChunkExecutor(source, low, high, prefetch=prefetch, timeout=timeout, nfe=nfe,
                                      recording=recording, safe_action=safe_action)
        self.stack = ObsStack(meta)
        self.session_id = uuid.uuid4().hex[:8]
        self.episode_index = -1
        self.t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.episode_index += 1
        self.t = 0
        self.stack.reset(obs)
        self.executor.reset(episode=f"{self.session_id}-{self.episode_index}", seed=seed)
        return obs, info

    def step(self, action: np.ndarray | None = None):
        """One env step with the policy's action (``action`` must be None: the policy drives)."""
        if action is not None:
            raise ValueError("PolicyEnv.step() takes no action: the served policy chooses it; "
                             "step the inner env (env.env) to act yourself")
        a, held = self.executor.act(self.stack.stacked(), self.t)
        obs, reward, terminated, truncated, info = self.env.step(a)
        self.stack.push(obs)
        info = dict(info)
        info["policy"] = {"held": held, "step": self.t, "action": a}
        self.t += 1
        return obs, reward, terminated, truncated, info

    def close(self):
        self.executor.close()
        super().close()
