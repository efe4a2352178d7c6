"""`PolicyEnv`: any Gymnasium env (sim or a robot adapter) driven by a served policy.

    env = PolicyEnv(make_env("dexart-bucket"), PolicyClient.connect("kf/dexart-bucket"))
    obs, info = env.reset(seed=0)
    while True:
        obs, reward, terminated, truncated, info = env.step()   # the policy picks the action
        if terminated or truncated:
            break

Inside: the last n_obs_steps observations are stacked, a ChunkExecutor runs the receding-horizon
schedule, and every action is finite and clipped to the env's action space before it reaches the
env. ``info["policy"]`` says whether the step was held by the watchdog and whether it was a seam
(the first action of a new chunk). ``delay_steps``, ``blend`` and ``realtime`` are the executor's
(client/executor.py): how a new chunk waits, and how it joins the one before.

With ``telemetry`` (a koopmanflow/telemetry/client.py ClientTelemetry) every step is logged to the session's Rerun
recording, on a session-wide ``step`` timeline (episode e's step t is ``offset_e + t``), and each
request carries that recording id and timeline step so the server logs its chunks beside them.
"""

from __future__ import annotations

import uuid

import gymnasium
import numpy as np

from .chunk import ChunkSource
from .executor import ChunkExecutor
from .obs_stack import ObsStack, check_env_spec


class _TimelineSource:
    """A ChunkSource wrapper that sets ``rec_step`` (the recording timeline step: the episode's offset +
    its step) on each request, so the server logs a chunk at the client's place on the timeline."""

    def __init__(self, source: ChunkSource, offsets: dict):
        self.source, self.offsets = source, offsets

    @property
    def metadata(self):
        return self.source.metadata

    def act(self, obs, *, episode=None, step: int = 0, **kw):
        return self.source.act(obs, episode=episode, step=step, rec_step=self.offsets.get(episode, 0) + step, **kw)

    def __getattr__(self, name):  # act_samples (bid's batched draw) where the source has it: no recording to place
        if name == "act_samples":
            return getattr(self.source, name)
        raise AttributeError(name)


class PolicyEnv(gymnasium.Wrapper):
    def __init__(self, env: gymnasium.Env, source: ChunkSource, *, prefetch: int = 0, timeout: float = 1.0,
                 nfe: int | None = None, recording: str | None = None, safe_action: np.ndarray | None = None,
                 telemetry=None, delay_steps: int = 0, blend: str = "replace", realtime: bool = False,
                 n_action_steps: int | None = None):
        super().__init__(env)
        meta = source.metadata
        check_env_spec(env.observation_space, env.action_space, meta)
        low = np.asarray(env.action_space.low, np.float32)
        high = np.asarray(env.action_space.high, np.float32)
        self.source = source
        self.telemetry = telemetry
        self._offsets: dict = {}  # episode id -> its first step on the recording timeline
        self._offset = 0
        if telemetry is not None:
            recording = recording or telemetry.recording_id
        asked = _TimelineSource(source, self._offsets) if recording else source
        self.executor = ChunkExecutor(asked, low, high, prefetch=prefetch, timeout=timeout, nfe=nfe,
                                      recording=recording, safe_action=safe_action, delay_steps=delay_steps,
                                      blend=blend, realtime=realtime, n_action_steps=n_action_steps)
        self.stack = ObsStack(meta)
        self.session_id = uuid.uuid4().hex[:8]
        self.episode_index = -1
        self.t = 0
        self._obs = None

    @property
    def timeline_step(self) -> int:
        """The current step on the recording timeline (session-wide, across episodes)."""
        return self._offset + self.t

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        if self.episode_index >= 0:
            self._offset += self.t
        self.episode_index += 1
        self.t = 0
        self.stack.reset(obs)
        episode = f"{self.session_id}-{self.episode_index}"
        self._offsets.clear()  # a pending request of the last episode is ignored by the executor anyway
        self._offsets[episode] = self._offset
        self.executor.reset(episode=episode, seed=seed)
        self._obs = obs
        if self.telemetry is not None:
            self.telemetry.episode_start(self._offset, self.episode_index, seed)
        return obs, info

    def step(self, action: np.ndarray | None = None, wait: float | None = None):
        """One env step with the policy's action (``action`` must be None: the policy drives). ``wait``:
        the most seconds to wait for a chunk in this step (real time: what is left of the control
        period; default the executor's timeout)."""
        if action is not None:
            raise ValueError("PolicyEnv.step() takes no action: the served policy chooses it; "
                             "step the inner env (env.env) to act yourself")
        chunks = self.executor.stats.chunks
        a, held = self.executor.act(self.stack.stacked(), self.t, wait=wait)
        obs, reward, terminated, truncated, info = self.env.step(a)
        self.stack.push(obs)
        info = dict(info)
        info["policy"] = {"held": held, "step": self.t, "action": a, "seam": self.executor.seam,
                          "energy": self.executor.energy}
        if self.telemetry is not None:
            st = self.executor.stats
            rtt = st.rtt_ms[-1] if st.chunks > chunks and st.rtt_ms else None
            self.telemetry.record_step(self.timeline_step, self._obs, a, held, info, terminated or truncated, rtt)
        self._obs = obs
        self.t += 1
        return obs, reward, terminated, truncated, info

    def close(self):
        self.executor.close()
        super().close()
