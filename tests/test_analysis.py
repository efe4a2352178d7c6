"""koopmanflow/telemetry/analysis.py: the pooled sums give kf-analyze's numbers exactly, so kf-eval's analysis
of the episodes it ran and kf-analyze's of a recording are one definition."""

import numpy as np
import pytest

from koopmanflow.telemetry.analysis import episode_stats, event_indicator, naive_highpass_energy, pool_stats


def test_pooled_sums_equal_kf_analyzes_numbers_on_the_same_series():
    from koopmanflow.telemetry.analyze import Episode, _numbers

    rng = np.random.default_rng(0)
    eps, stats = [], []
    for i in range(3):
        L = 40 + 7 * i
        steps = np.arange(L)
        e_inv, e_var = rng.random(L), rng.random(L)
        acts = rng.standard_normal((L, 4)).cumsum(0)
        events = sorted(rng.choice(L, 3, replace=False).tolist())
        e_var[events] += 2.0  # v_var rises at the events
        eps.append(Episode("r", i, steps, e_inv, e_var, naive_highpass_energy(acts, 0.8),
                           event_indicator(steps, events, 2), events, ["contact"] * 3))
        stats.append(episode_stats(e_inv, e_var, acts, events, 0.8, window=2))
    ref, ours = _numbers(eps), pool_stats(stats)
    for k in ("corr_v_var", "corr_naive_highpass", "event_away_ratio_v_inv"):
        assert ours[k] == pytest.approx(ref[k], rel=1e-9, abs=1e-12), k
    assert ours["corr_v_var"] > 0.3 and ours["steps"] == ref["steps"] and ours["event_steps"] == ref["event_steps"]


def test_flat_signals_and_no_events_give_no_correlation():
    s = episode_stats(np.ones(20), np.ones(20), np.zeros((20, 2)), [5], 0.8)
    assert pool_stats([s])["corr_v_var"] is None  # a constant v_var
    s = episode_stats(np.ones(20), np.arange(20.0), np.zeros((20, 2)), [], 0.8)
    out = pool_stats([s])
    assert out["corr_v_var"] is None and out["events"] == 0 and out["event_away_ratio_v_inv"] is None
    assert pool_stats([])["steps"] == 0
