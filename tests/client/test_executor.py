"""ChunkExecutor schedule, alignment, safety checks and watchdog, with an in-test chunk source."""

import math
import threading
import time

import numpy as np
import pytest

from koopmanflow.client import Chunk, ChunkExecutor, PolicyTimeout
from koopmanflow.protocol import ArraySpec, PolicyMetadata

T, A, N_ACT = 8, 2, 4


class StepSource:
    """actions[i] = asked_step + i (both dims): an executed action names the step it was planned for."""

    def __init__(self, delay=0.0, fail_steps=(), nan_steps=(), offset=0.0):
        self.delay, self.fail_steps, self.nan_steps, self.offset = delay, set(fail_steps), set(nan_steps), offset
        self.asked: list[int] = []
        self.gate = threading.Event()
        self.gate.set()
        self._meta = PolicyMetadata(name="s", obs_spec={"x": ArraySpec((1,))}, action_dim=A, horizon=T,
                                    n_action_steps=N_ACT)

    @property
    def metadata(self):
        return self._meta

    def act(self, obs, *, episode=None, step=0, nfe=None, seed=None, recording=None, rec_step=None):
        self.asked.append(step)
        self.gate.wait()
        if self.delay:
            time.sleep(self.delay)
        if step in self.fail_steps:
            raise PolicyTimeout("no replica")
        a = (step + np.arange(T, dtype=np.float32))[:, None].repeat(A, 1) + self.offset
        if step in self.nan_steps:
            a[2, 0] = np.nan
        return Chunk(actions=a, energy_inv=np.zeros(T), energy_var=np.zeros(T), step=step, rtt_ms=1.0, infer_ms=0.5)


OBS = {"x": np.zeros((1, 1), np.float32)}


def run(ex, steps):
    out = []
    for s in range(steps):
        a, held = ex.act(OBS, s)
        out.append((float(a[0]), held))
    return out


def test_receding_horizon_asks_every_n_action_steps_and_never_replays():
    src = StepSource()
    ex = ChunkExecutor(src, np.full(A, -100), np.full(A, 100))
    out = run(ex, 12)
    assert src.asked == [0, 4, 8]
    assert [a for a, _ in out] == list(range(12)) and not any(h for _, h in out)
    assert ex.stats.chunks == 3 and ex.stats.holds == 0


@pytest.mark.parametrize("k", [1, 2, 3])
def test_prefetch_asks_k_steps_early_and_stays_aligned(k):
    src = StepSource()
    ex = ChunkExecutor(src, np.full(A, -100), np.full(A, 100), prefetch=k)
    out = run(ex, 20)
    assert [a for a, _ in out] == list(range(20))  # every step got the action planned for it, once
    assert src.asked[:2] == [0, N_ACT - k]  # the first prefetch goes out k steps before step N_ACT
    assert all(b - a == N_ACT for a, b in zip(src.asked[1:], src.asked[2:]))


def test_late_chunk_drops_the_steps_it_missed():
    src = StepSource()
    src.gate.clear()
    ex = ChunkExecutor(src, np.full(A, -100), np.full(A, 100), timeout=0.05)
    a0, held0 = ex.act(OBS, 0)
    a1, held1 = ex.act(OBS, 1)
    assert held0 and held1 and ex.stats.holds == 2
    src.gate.set()
    a2, held2 = ex.act(OBS, 2)  # the chunk asked at step 0 arrives: index 2 for step 2
    assert not held2 and a2[0] == 2.0
    assert src.asked == [0]


def test_a_failed_request_lets_the_old_chunk_run_on_then_resumes():
    src = StepSource(fail_steps={4})
    ex = ChunkExecutor(src, np.full(A, -100), np.full(A, 100), timeout=0.5)
    out = run(ex, 9)
    assert out[3] == (3.0, False) and out[4] == (4.0, False)  # the chunk asked at 0 still covers step 4
    assert out[5] == (5.0, False) and src.asked[:3] == [0, 4, 5]  # asked again at step 5, aligned
    assert ex.stats.failures == 1 and ex.stats.holds == 0 and "no replica" in ex.stats.last_error


def test_a_failed_request_with_nothing_queued_holds_the_last_action():
    src = StepSource(fail_steps={0, 9})
    ex = ChunkExecutor(src, np.full(A, -100), np.full(A, 100), timeout=0.5, n_action_steps=T,
                       safe_action=np.array([-1.0, -1.0]))
    out = run(ex, 11)
    assert out[0] == (-1.0, True)  # no chunk yet: the safe action
    assert out[1] == (1.0, False) and out[8] == (8.0, False)  # the chunk asked at 1 covers 1..8
    assert out[9] == (8.0, True)  # the request at 9 failed and nothing is queued: the last action held
    assert out[10] == (10.0, False) and src.asked == [0, 1, 9, 10]
    assert ex.stats.failures == 2 and ex.stats.holds == 2


def test_non_finite_chunk_is_rejected_and_first_hold_is_the_safe_action():
    src = StepSource(nan_steps={0})
    ex = ChunkExecutor(src, np.full(A, -100), np.full(A, 100), safe_action=np.array([7.0, 7.0]))
    a, held = ex.act(OBS, 0)
    assert held and a.tolist() == [7.0, 7.0] and ex.stats.rejected == 1
    a, held = ex.act(OBS, 1)
    assert not held and a[0] == 1.0


def test_actions_are_clipped_to_the_action_space():
    src = StepSource(offset=10.0)
    ex = ChunkExecutor(src, np.array([-1.0, 0.0]), np.array([1.0, 10.5]))
    a, _ = ex.act(OBS, 0)
    b, _ = ex.act(OBS, 1)
    assert a.tolist() == [1.0, 10.0] and b.tolist() == [1.0, 10.5] and ex.stats.clipped == 2


def test_reset_drops_the_plan():
    src = StepSource()
    ex = ChunkExecutor(src, None, None)
    run(ex, 2)
    ex.reset(episode="e2")
    ex.act(OBS, 0)
    assert src.asked == [0, 0]


def test_bad_schedule_parameters_are_refused():
    with pytest.raises(ValueError, match="prefetch"):
        ChunkExecutor(StepSource(), None, None, prefetch=N_ACT)
    with pytest.raises(ValueError, match="n_action_steps"):
        ChunkExecutor(StepSource(), None, None, n_action_steps=T + 1)


# ---- delays, joins, seams, generations ----

class SeqSource(StepSource):
    """Chunk n holds 100 * n + its index, so a join's mixture is visible. With ``plan`` (the steps
    the executor asks at, in order) n is the asked step's place in it: requests in flight together
    run on the executor's threads in either order, so numbering by call order would race. Without
    it, n counts calls (for tests whose requests never overlap)."""

    def __init__(self, plan=None, **kw):
        super().__init__(**kw)
        self.plan, self.n, self._lock = plan, 0, threading.Lock()

    def number(self, step):
        if self.plan is not None:
            assert step in self.plan, f"asked at step {step}, outside the plan {self.plan}"
            return self.plan.index(step)
        with self._lock:
            self.n += 1
            return self.n - 1

    def act(self, obs, *, step=0, **kw):
        c = super().act(obs, step=step, **kw)
        c.actions = (100.0 * self.number(step) + np.arange(T, dtype=np.float32))[:, None].repeat(A, 1)
        return c


@pytest.mark.parametrize("d", [0, 1, 2, 3, 4, 5, 6, 7])
def test_a_delayed_chunk_is_used_d_steps_after_it_was_asked_and_the_old_one_runs_meanwhile(d):
    src = StepSource()
    ex = ChunkExecutor(src, np.full(A, -100), np.full(A, 100), delay_steps=d)
    out = run(ex, 40)
    assert [a for a, _ in out] == list(range(40)) and not any(h for _, h in out)  # aligned by step, no gap
    s = min(N_ACT, T - d)  # each chunk runs s steps
    assert ex.stride == s
    asked = src.asked
    assert all(b - a == s for a, b in zip(asked[1:], asked[2:]))
    # the chunk asked at step t is first executed at t + d (a seam there), never earlier
    seams = []
    ex2 = ChunkExecutor(StepSource(), np.full(A, -100), np.full(A, 100), delay_steps=d)
    for t in range(40):
        ex2.act(OBS, t)
        if ex2.seam:
            seams.append(t)
    assert seams[0] == 0 and all(t - d in ex2.source.asked for t in seams[1:])


def test_a_delay_of_d_steps_at_t_4_executes_what_the_kinetix_protocol_does():
    # T = 4, 3 executed: the first chunk runs its 3 steps (4 at d = 3), then d = 2 runs 2 steps a chunk
    # (indices 2, 3) and d = 3 one (index 3)
    meta = PolicyMetadata(name="s", obs_spec={"x": ArraySpec((1,))}, action_dim=A, horizon=4, n_action_steps=3)

    class Four(SeqSource):
        @property
        def metadata(self):
            return meta

        def act(self, obs, *, step=0, **kw):
            self.asked.append(step)
            a = (100.0 * self.number(step) + np.arange(4, dtype=np.float32))[:, None].repeat(A, 1)
            return Chunk(actions=a, energy_inv=np.zeros(4), energy_var=np.zeros(4), step=step)

    for d, plan, want in ((2, [0, 1, 3, 5, 7], [0, 1, 2, 102, 103, 202, 203, 302]),
                          (3, list(range(8)), [0, 1, 2, 3, 103, 203, 303, 403])):
        want_asked = plan[:4]
        src = Four(plan=plan)
        ex = ChunkExecutor(src, None, None, delay_steps=d)
        acts = [float(ex.act(OBS, t)[0][0]) for t in range(8)]
        assert src.asked[:4] == want_asked and acts == want, (d, src.asked, acts)


_E = math.exp(-0.01)


@pytest.mark.parametrize("blend,mix", [
    ("replace", lambda o, n: n),
    # chunk 0 covers 0..7, chunk 1 (asked at 4) 4..11: on 4..7 both; LeRobot's weights 0.3 / 0.7 etc.
    ("weighted_average", lambda o, n: 0.3 * o + 0.7 * n),
    ("average", lambda o, n: 0.5 * o + 0.5 * n),
    ("conservative", lambda o, n: 0.7 * o + 0.3 * n),
    ("temporal_ensemble", lambda o, n: (o + _E * n) / (1 + _E)),  # ACT: weights exp(-0.01 i), oldest first
])
def test_joins_on_the_overlap_by_hand(blend, mix):
    want = [0, 1, 2, 3, *(mix(s, 100 + s - 4) for s in (4, 5, 6, 7))]  # chunk 1 holds 100 + index, index 0 at step 4
    src = SeqSource(plan=[0, 4])
    ex = ChunkExecutor(src, None, None, blend=blend)
    acts = [float(ex.act(OBS, t)[0][0]) for t in range(8)]
    assert acts == pytest.approx(want, rel=1e-6)
    assert src.asked == [0, 4]


def test_crossfade_ramps_from_the_queue_to_the_new_chunk_across_the_overlap():
    # chunk 0 covers 0..7, chunk 1 (asked at 4, 100 + index) 4..11: 4 shared steps, new weights 1/5 .. 4/5
    src = SeqSource(plan=[0, 4])
    ex = ChunkExecutor(src, None, None, blend="crossfade")
    acts = [float(ex.act(OBS, t)[0][0]) for t in range(8)]
    ramp = [(1 - w) * s + w * (100 + s - 4) for s, w in zip((4, 5, 6, 7), (0.2, 0.4, 0.6, 0.8))]
    assert acts == pytest.approx([0, 1, 2, 3, *ramp], rel=1e-6)
    # the largest step-to-step jump is a fifth of the gap between the chunks (replace jumps by all of it)
    assert max(abs(b - a) for a, b in zip(acts, acts[1:])) == pytest.approx(1 + 0.2 * 96, rel=1e-6)


def test_crossfade_under_a_delay_ramps_over_the_steps_both_chunks_cover():
    # d = 2: chunk 0 runs 0..3 and chunk 1, asked at 2 (100 + index), is usable from 4; both cover 4..7
    src = SeqSource(plan=[0, 2, 6])
    ex = ChunkExecutor(src, None, None, blend="crossfade", delay_steps=2)
    acts = [float(ex.act(OBS, t)[0][0]) for t in range(8)]
    assert src.asked[:2] == [0, 2]
    ramp = [(1 - w) * s + w * (100 + s - 2) for s, w in zip((4, 5, 6, 7), (0.2, 0.4, 0.6, 0.8))]
    assert acts == pytest.approx([0, 1, 2, 3, *ramp], rel=1e-6)


def test_temporal_ensembling_folds_three_predictions():
    src = SeqSource(plan=[0, 2, 4, 6])
    ex = ChunkExecutor(src, None, None, n_action_steps=2, blend="temporal_ensemble")
    acts = [float(ex.act(OBS, t)[0][0]) for t in range(7)]
    assert src.asked[:4] == [0, 2, 4, 6]
    w = [math.exp(-0.01 * i) for i in range(3)]
    # step 6: chunk 0 (index 6), chunk 1 (asked at 2: index 4 -> 104), chunk 2 (asked at 4: 202), chunk 3 (asked at 6: 300)
    w4 = [math.exp(-0.01 * i) for i in range(4)]
    preds6 = [6, 104, 202, 300]
    assert acts[6] == pytest.approx(sum(a * b for a, b in zip(w4, preds6)) / sum(w4), rel=1e-6)
    preds4 = [4, 102, 200]
    assert acts[4] == pytest.approx(sum(a * b for a, b in zip(w, preds4)) / sum(w), rel=1e-6)


def test_a_chunk_in_flight_at_a_reset_is_never_executed():
    src = SeqSource()
    src.gate.clear()
    ex = ChunkExecutor(src, None, None, timeout=0.02)
    a, held = ex.act(OBS, 0)  # asked at step 0 of episode 1; the server is slow
    assert held
    ex.reset(episode="e2")  # the episode ends while it is in flight
    src.gate.set()
    time.sleep(0.05)  # the old reply lands now
    a, held = ex.act(OBS, 0)
    assert not held and float(a[0]) == 100.0  # the new episode's own chunk (the second request), not chunk 0
    assert ex.stats.chunks == 1


def test_real_time_never_waits_while_the_queue_has_an_action():
    src = StepSource(delay=0.2)
    ex = ChunkExecutor(src, None, None, realtime=True, timeout=1.0)
    a, held = ex.act(OBS, 0)  # nothing queued: waits for the first chunk
    assert not held and float(a[0]) == 0.0
    t0 = time.perf_counter()
    for t in range(1, 6):  # the request at step 4 is slow; steps 4 and 5 run on the old chunk
        a, held = ex.act(OBS, t)
        assert not held and float(a[0]) == t
    assert time.perf_counter() - t0 < 0.15 and ex.stats.late_steps >= 1
    time.sleep(0.25)
    a, held = ex.act(OBS, 6)
    assert float(a[0]) == 6.0 and ex.seam  # the late chunk (asked at 4), aligned: index 2 at step 6
    assert ex.stats.dropped_steps == 2


def test_rtc_sends_the_committed_prefix_and_replaces_from_the_first_usable_step():
    class PrefixSource(SeqSource):
        def __init__(self):
            super().__init__(plan=[0, 2, 6, 10])
            self.prefixes = []

        def act(self, obs, *, step=0, prefix=None, **kw):
            self.prefixes.append(None if prefix is None else np.array(prefix))
            return super().act(obs, step=step, **kw)

    src = PrefixSource()
    ex = ChunkExecutor(src, None, None, delay_steps=2, blend="rtc")
    acts = [float(ex.act(OBS, t)[0][0]) for t in range(10)]
    # T = 8, 4 executed, d = 2: asked at 0 (nothing queued: no prefix), then at 2, 6, ...
    assert src.asked[:3] == [0, 2, 6] and src.prefixes[0] is None
    # the request at step 2 commits steps 2 and 3 of the first chunk (values 2, 3), used from step 4
    np.testing.assert_array_equal(src.prefixes[1][:, 0], [2.0, 3.0])
    np.testing.assert_array_equal(src.prefixes[2][:, 0], [104.0, 105.0])  # chunk 1 (asked at 2) at steps 6, 7
    assert acts == [0, 1, 2, 3, 102, 103, 104, 105, 202, 203]


class SampleSource(StepSource):
    """bid's samples: actions[i] = asked step + i + off(seed, asked step, i), so each noise seed draws
    a chunk of its own."""

    def __init__(self, off):
        super().__init__()
        self.off, self.seeds = off, []

    def act(self, obs, *, step=0, seed=None, **kw):
        self.seeds.append((step, seed))
        j = None if seed is None else seed // 2**31  # the sample: bid draws sample j from seed + j * 2^31
        c = super().act(obs, step=step, seed=seed, **kw)
        c.actions = c.actions + np.array([self.off(j, step, i) for i in range(T)], np.float32)[:, None]
        c.rtt_ms = 1.0 + (j or 0)
        return c


def test_bid_draws_its_samples_and_keeps_the_one_closest_to_the_queue_on_the_shared_steps():
    table = {0: [0, 9, 9, 9, 9, 9, 9, 9], 4: [6, 0.5, 9, -1, 9, 2, 9, 9]}  # sample j of the request at step t
    src = SampleSource(lambda seed, step, i: table[step][seed])
    ex = ChunkExecutor(src, None, None, blend="bid", seed=0)
    acts = [float(ex.act(OBS, t)[0][0]) for t in range(8)]
    # 8 samples a request, seeds 0 + j * 2^31 (episodes seeded 0, 1, ... share none); the first chunk is
    # sample 0 (offset 0: nothing ran yet)
    assert sorted(src.seeds) == [(s, j * 2**31) for s in (0, 4) for j in range(8)]
    # at step 4 the queue holds 4 .. 7 (offset 0) on the 4 steps both cover: sample 1 (offset 0.5)
    # is closest there (cost 0.25 (1 + rho + rho^2 + rho^3)); sample 0 has offset 6
    assert acts == pytest.approx([0, 1, 2, 3, 4.5, 5.5, 6.5, 7.5])
    assert ex.stats.bid_switches == 1 and ex.stats.chunks == 2
    assert ex.stats.rtt_ms == [8.0, 8.0]  # a chunk's round trip is its slowest sample's


def test_bid_without_a_shared_step_keeps_the_smallest_seam(monkeypatch):
    # all 8 executed: nothing queued when the next chunk comes, so the seam itself decides
    table = {0: [0, 9, 9, 9, 9, 9, 9, 9], 8: [0, 9, 9, -1, 6, 0.5, 9, 9]}
    src = SampleSource(lambda seed, step, i: table[step][seed])
    ex = ChunkExecutor(src, None, None, blend="bid", seed=0, n_action_steps=8)
    acts = [float(ex.act(OBS, t)[0][0]) for t in range(9)]
    # after 7, step 8's samples start at 8 + table[j]: sample 3 (offset -1) starts at 7, no jump
    assert acts[:8] == pytest.approx(list(range(8))) and acts[8] == pytest.approx(7.0)


@pytest.mark.parametrize("rho,winner", [(0.5, 1.0), (0.1, 2.0)])
def test_bid_weights_the_shared_steps_by_rho_to_the_i(monkeypatch, rho, winner):
    import koopmanflow.client.executor as executor

    monkeypatch.setattr(executor, "BID_DECAY", rho)
    # request at step 4: sample 1 is off by 1 on all 4 shared steps (cost 1 + rho + rho^2 + rho^3); sample 2
    # is exact on the first and off by 2 on the others (4 (rho + rho^2 + rho^3)); the rest are far off.
    # rho = 0.5: 1.875 against 3.5, sample 1; rho = 0.1: 1.111 against 0.444, sample 2
    def off(seed, step, i):
        if step == 0:
            return 0.0 if seed == 0 else 50.0
        return {1: 1.0, 2: 0.0 if i == 0 else 2.0}.get(seed, 50.0)

    ex = ChunkExecutor(SampleSource(off), None, None, blend="bid", seed=0)
    acts = [float(ex.act(OBS, t)[0][0]) for t in range(6)]
    assert acts[4] == pytest.approx(4.0 + (winner == 1.0)) and acts[5] == pytest.approx(5.0 + winner)


def test_bid_uses_the_samples_that_answered_and_fails_only_when_none_did():
    class Flaky(SampleSource):
        def act(self, obs, *, step=0, seed=None, **kw):
            if step == 4 and seed != 5 * 2**31 or step == 8:
                raise PolicyTimeout("no replica")
            return super().act(obs, step=step, seed=seed, **kw)

    ex = ChunkExecutor(Flaky(lambda seed, step, i: 0.25 * seed), None, None, blend="bid", seed=0)
    acts = [float(ex.act(OBS, t)[0][0]) for t in range(9)]
    assert acts[4:8] == pytest.approx([5.25 + i for i in range(4)])  # the one sample that answered at step 4
    assert ex.stats.sample_failures == 7 + 8 and ex.stats.failures == 1 and "no replica" in ex.stats.last_error
    ex.close()


def test_bid_in_process_draws_all_samples_in_one_call_equal_to_single_calls(tiny_ckpt):
    from koopmanflow.client import InProcessSource
    from koopmanflow.server.local_policy import LocalPolicy

    src = InProcessSource(LocalPolicy.load(tiny_ckpt("dexart-laptop")))
    md = src.metadata
    rng = np.random.default_rng(0)
    obs = {k: rng.standard_normal((md.n_obs_steps, *s.shape)).astype(np.float32) for k, s in md.obs_spec.items()}
    many = src.act_samples(obs, [3, 4, None], step=2)
    assert len(many) == 3 and all(c.batch == 3 for c in many)
    for c, s in zip(many[:2], (3, 4)):
        np.testing.assert_allclose(c.actions, src.act(obs, seed=s).actions, atol=1e-5)
    assert not np.allclose(many[0].actions, many[1].actions)  # the seeds draw different chunks


def test_the_recording_timeline_wrapper_keeps_bids_batched_draw():
    from koopmanflow.client.gym_wrapper import _TimelineSource

    class Batched(StepSource):
        def act_samples(self, obs, seeds, **kw):
            return ["batched", len(seeds)]

    wrapped = _TimelineSource(Batched(), {})
    assert wrapped.act_samples(OBS, [1, 2]) == ["batched", 2]
    assert not hasattr(_TimelineSource(StepSource(), {}), "act_samples")  # a source without one: 8 single calls
