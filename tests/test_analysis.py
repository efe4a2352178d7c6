"""koopmanflow/telemetry/analysis.py: the pooled sums give kf-analyze's numbers exactly, so kf-eval's analysis
of the episodes it ran and kf-analyze's of a recording are one definition."""

import numpy as np
import pytest

from koopmanflow.telemetry.analysis import episode_stats, event_indicator, naive_highpass_energy, pool_stats


def test_the_within_and_change_forms_by_hand():
    from koopmanflow.telemetry.analysis import form_series

    x, y = np.array([1.0, 3.0, 2.0, 2.0]), np.array([0.0, 1.0, 1.0, 0.0])
    fx, fy = form_series(x, y, "within")
    assert fx.tolist() == [-1.0, 1.0, 0.0, 0.0] and fy.tolist() == [-0.5, 0.5, 0.5, -0.5]
    fx, fy = form_series(x, y, "change")
    assert fx.tolist() == [0.0, 2.0, 1.0, 0.0] and fy.tolist() == y.tolist()
    # two episodes whose v_var levels differ and whose events sit in the high one: a pooled r, but
    # inside each episode v_var is flat, so the within form has none to find (a flat series: None)
    a = episode_stats(np.ones(10), np.full(10, 5.0), np.zeros((10, 2)), [4], 0.8, window=1)
    b = episode_stats(np.ones(10), np.full(10, 1.0), np.zeros((10, 2)), [], 0.8, window=1)
    out = pool_stats([a, b])
    assert out["corr_v_var"] > 0.3 and out["corr_v_var_within"] is None and out["corr_v_var_change"] is None
    with pytest.raises(ValueError, match="unknown form"):
        form_series(x, y, "rank")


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
    forms = [f"corr_{b}_{f}" for b in ("v_var", "naive_highpass") for f in ("within", "change")]
    for k in ("corr_v_var", "corr_naive_highpass", "event_away_ratio_v_inv", *forms):
        assert ours[k] == pytest.approx(ref[k], rel=1e-9, abs=1e-12), k
    assert ours["corr_v_var"] > 0.3 and ours["steps"] == ref["steps"] and ours["event_steps"] == ref["event_steps"]


def test_flat_signals_and_no_events_give_no_correlation():
    s = episode_stats(np.ones(20), np.ones(20), np.zeros((20, 2)), [5], 0.8)
    assert pool_stats([s])["corr_v_var"] is None  # a constant v_var
    s = episode_stats(np.ones(20), np.arange(20.0), np.zeros((20, 2)), [], 0.8)
    out = pool_stats([s])
    assert out["corr_v_var"] is None and out["events"] == 0 and out["event_away_ratio_v_inv"] is None
    assert pool_stats([])["steps"] == 0
