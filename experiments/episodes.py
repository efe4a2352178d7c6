"""What the stage diagnostics share: one episode's start, driven by a policy or by a scripted expert.
(Imported by the scripts beside it; Python puts a script's own folder on its path.)"""

from __future__ import annotations


def start_episode(env, seed: int, policy_env=None, expert_factory=None):
    """Reset for ``seed``: (the first observation, ``step(obs)`` -> env.step's 5-tuple). With ``policy_env``
    (a PolicyEnv over ``env``) the policy acts; otherwise ``expert_factory(env, seed)``'s expert does."""
    if policy_env is not None:
        obs, _ = policy_env.reset(seed=seed)
        return obs, lambda obs: policy_env.step()
    obs, _ = env.reset(seed=seed)
    ex = expert_factory(env, seed)
    ex.reset()
    return obs, lambda obs: env.step(ex.act(obs))


def first_stages(touch, success) -> str | None:
    """The stages every task starts with: "success" (at the end), "dropped" (succeeded at some step, not at
    the end), "no_touch" (never touched the object); None when the episode got past them and failed later."""
    if success[-1]:
        return "success"
    if success.any():
        return "dropped"
    return None if touch.any() else "no_touch"
