"""The Gymnasium wrapper and the runner over an in-process policy (unit: an in-test env double)."""

import gymnasium
import numpy as np
import pytest
from tests.client.dummy_server import N, S, DummyPolicy
from gymnasium import spaces

from koopmanflow.client import InProcessSource, PolicyError, SpecMismatch
from koopmanflow.client.gym_wrapper import PolicyEnv
from koopmanflow.client.runner import run_episodes


class LineEnv(gymnasium.Env):
    """agent_pos[0] is the step index; success once step 6 is reached."""

    def __init__(self, state_dim=S, action_dim=3, nan_at=None):
        self.observation_space = spaces.Dict({"agent_pos": spaces.Box(-np.inf, np.inf, (state_dim,), np.float32),
                                              "point_cloud": spaces.Box(-1, 1, (N, 3), np.float32)})
        self.action_space = spaces.Box(-0.5, 0.5, (action_dim,), np.float32)
        self.nan_at, self.actions = nan_at, []

    def _obs(self):
        pos = np.full(self.observation_space["agent_pos"].shape, float(self.t), np.float32)
        if self.nan_at == self.t:
            pos[0] = np.nan
        return {"agent_pos": pos, "point_cloud": np.zeros((N, 3), np.float32)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {"success": False, "events": []}

    def step(self, action):
        assert self.action_space.contains(action), action
        self.actions.append(action.copy())
        self.t += 1
        return self._obs(), 1.0, False, self.t >= 10, {"success": self.t >= 6, "events": []}


class BlipEnv(LineEnv):
    """Reports success only at step 3 (a transient), not at its end."""

    def step(self, action):
        obs, r, term, trunc, info = super().step(action)
        info["success"] = self.t == 3
        return obs, r, term, trunc, info


def test_policy_env_is_a_plain_gymnasium_loop_with_clipped_actions():
    env = PolicyEnv(LineEnv(), InProcessSource(DummyPolicy()))
    obs, _ = env.reset(seed=0)
    for t in range(8):
        obs, r, term, trunc, info = env.step()
        assert not info["policy"]["held"] and info["policy"]["step"] == t
    acts = np.array(env.unwrapped.actions)[:, 0]
    # chunk asked at step 0 with agent_pos 0: 0, .01, .02, .03; then at step 4 with agent_pos 4 -> clipped to 0.5
    np.testing.assert_allclose(acts[:4], [0, 0.01, 0.02, 0.03], atol=1e-6)
    assert (acts[4:] == 0.5).all() and env.executor.stats.clipped == 4


def test_runner_summary_counts_success_and_lengths():
    s = run_episodes(LineEnv(), InProcessSource(DummyPolicy()), episodes=3, seed=5, env_id="line",
                     stop_on_success=True)
    assert s.episodes == 3 and s.success_rate == 1.0 and s.episode_lengths == [6, 6, 6]
    assert [e.seed for e in s.per_episode] == [5, 6, 7] and s.holds == 0 and s.chunks == 6
    s2 = run_episodes(LineEnv(), InProcessSource(DummyPolicy()), episodes=1)  # default: run out, judge the last step
    assert s2.episode_lengths == [10] and s2.success_rate == 1.0
    assert "success 100%" in s.to_text()
    s3 = run_episodes(BlipEnv(), InProcessSource(DummyPolicy()), episodes=1)
    assert s3.success_rate == 0.0  # a transient success mid-episode is not an episode's success
    assert s3.ever_success_rate == 1.0 and s3.per_episode[0].ever_success  # but it is reported as one
    assert "at some step: 100%" in s3.to_text()


def test_spec_mismatch_is_refused_up_front():
    with pytest.raises(SpecMismatch, match="agent_pos"):
        PolicyEnv(LineEnv(state_dim=S + 1), InProcessSource(DummyPolicy()))
    with pytest.raises(SpecMismatch, match="actions"):
        PolicyEnv(LineEnv(action_dim=4), InProcessSource(DummyPolicy()))


def test_bad_observation_is_held_not_sent_to_the_model():
    env = PolicyEnv(LineEnv(nan_at=0), InProcessSource(DummyPolicy()))
    env.reset()
    _, _, _, _, info = env.step()
    assert info["policy"]["held"] and "non_finite" in env.executor.stats.last_error
    with pytest.raises(PolicyError):
        InProcessSource(DummyPolicy()).act({"agent_pos": np.zeros((1, S), np.float64)})


def test_seam_stats_split_the_jumps_at_seams_from_those_inside_chunks():
    from koopmanflow.client.runner import pool_seams, seam_stats

    # one dim, range 2: steps 0..5, a chunk seam at step 3 (a jump of 1.0 = 0.5 range), inside 0.1 (0.05)
    a = np.array([[0.0], [0.1], [0.2], [1.2], [1.3], [1.4]])
    seams = np.array([True, False, False, True, False, False])
    held = np.zeros(6, bool)
    s = seam_stats(a, seams, held, np.array([2.0]))
    assert s["seam_n"] == 1 and s["within_n"] == 4 and s["seam_sum"] == pytest.approx(0.5)
    assert s["within_sum"] == pytest.approx(0.2) and s["max_jump"] == pytest.approx(0.5)
    assert pool_seams([s]) == pytest.approx(0.5 / 0.05)
    # a held step (and the one after it) counts on neither side
    held[4] = True
    s2 = seam_stats(a, seams, held, np.array([2.0]))
    assert s2["within_n"] == 2 and s2["seam_n"] == 1
    assert pool_seams([{"seam_sum": 0, "seam_n": 0, "within_sum": 1, "within_n": 1}]) is None  # no seam: no ratio


def test_a_kf_client_option_is_one_declaration():
    import dataclasses

    from koopmanflow.client.cli import ClientArgs, build_parser
    from koopmanflow.cliargs import arg, build

    @dataclasses.dataclass
    class More(ClientArgs):
        canary: float = arg(0.5, help="a test-only option, to see it reach --help")

    ap = build_parser(More)
    assert "--canary" in ap.format_help() and "a test-only option" in ap.format_help()
    a = build(More, ap.parse_args(["--env", "dexart-bucket", "--canary", "2", "--delay-steps", "2", "--blend", "rtc"]))
    assert a.canary == 2.0 and a.execution.delay_steps == 2 and a.execution.blend == "rtc"
    assert a.connect == ["tcp/127.0.0.1:7447"] and a.no_progress is False  # the defaults as before
