"""ehservo.margin.period_margin's search, on stand-in clean/unclean rules (the real runs are in the study test)."""

from __future__ import annotations

import pytest

from ehservo import margin


def search(monkeypatch, is_clean, **kw):
    tried = []

    def fake(config, controller, limit):
        period = config.controller_period_s
        tried.append(period)
        return (True, "") if is_clean(period) else (False, f"unclean at {period:g}")

    monkeypatch.setattr(margin, "run_is_clean", fake)
    return margin.period_margin(2, "C1", **kw), tried


def test_walks_the_last_octave_and_stops_at_the_octave_that_failed(monkeypatch):
    # Unclean only at 0.8 ms exactly: the doubling meets it, the walk from 0.4 ms ends just below it.
    result, tried = search(monkeypatch, lambda p: abs(p - 8e-4) > 1e-12)
    assert result.first_unclean_period_s == pytest.approx(8e-4)
    assert 0.98 * 8e-4 < result.largest_clean_period_s < 8e-4
    assert max(tried) == pytest.approx(8e-4)  # never past the failed octave
    assert len(tried) < 45


def test_reports_the_first_unclean_period_from_below_not_an_island_above(monkeypatch):
    # Clean below 0.5 ms and again in [0.6, 0.7) ms: the answer is the edge at 0.5 ms.
    result, _ = search(monkeypatch, lambda p: p < 5e-4 or 6e-4 <= p < 7e-4)
    assert result.largest_clean_period_s < 5e-4 <= result.first_unclean_period_s < 5e-4 * 1.02
    assert result.reason.startswith("unclean at")


def test_clean_everywhere_ends_at_the_search_limit(monkeypatch):
    result, tried = search(monkeypatch, lambda p: True, max_period_s=5e-3)
    assert result.largest_clean_period_s == pytest.approx(5e-3)
    assert result.first_unclean_period_s is None
    assert max(tried) == pytest.approx(5e-3)


def test_unclean_at_the_scenarios_own_period(monkeypatch):
    result, tried = search(monkeypatch, lambda p: False)
    assert result.largest_clean_period_s is None
    assert result.first_unclean_period_s == pytest.approx(1e-4)
    assert len(tried) == 1


def test_resolution_must_exceed_one():
    with pytest.raises(ValueError, match="resolution must be > 1"):
        margin.period_margin(2, "C1", resolution=1.0)
