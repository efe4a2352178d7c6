"""ChunkExecutor schedule, alignment, safety checks and watchdog, with an in-test chunk source."""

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


def test_failed_request_holds_last_action_then_resumes():
    src = StepSource(fail_steps={4})
    ex = ChunkExecutor(src, np.full(A, -100), np.full(A, 100), timeout=0.5)
    out = run(ex, 9)
    assert out[3] == (3.0, False) and out[4] == (3.0, True)  # held the last executed action
    assert out[5] == (5.0, False)  # asked again at step 5 and resumed aligned
    assert ex.stats.failures == 1 and ex.stats.holds == 1 and "no replica" in ex.stats.last_error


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
