"""The training progress bar: env steps toward total_steps, or with --minutes the elapsed time
toward the budget with the env steps done beside it."""

from __future__ import annotations

import io

from dreamer_sac.training.progress import Progress


def test_without_a_time_budget_the_bar_counts_env_steps_toward_total_steps():
    out = io.StringIO()
    bar = Progress(100, 10, None, "dreamer-sac", file=out)
    for _ in range(5):
        bar.advance()
    assert bar._bar.n == 15 and bar._bar.total == 100
    bar.close()
    assert "15/100" in out.getvalue()


def test_with_minutes_the_bar_shows_the_time_budget_and_the_env_steps_done():
    out = io.StringIO()
    clock = {"t": 1000.0}
    import dreamer_sac.training.progress as progress

    real = progress.time.perf_counter
    progress.time.perf_counter = lambda: clock["t"]
    try:
        bar = Progress(40_000, 0, 2.0, "dreamer-sac", file=out, started=1000.0)
        assert bar._bar.total == 120.0  # seconds of the 2-minute budget, not the 40,000 env steps
        for _ in range(1234):
            clock["t"] += 0.05
            bar.advance()
        bar.postfix(sps="20.0")
        assert abs(bar._bar.n - 61.7) < 1e-6  # elapsed seconds
        bar._bar.refresh()
        text = out.getvalue()
        assert "of 02:00 (2 min)" in text and "1,234 env steps" in text and "sps=20.0" in text
        clock["t"] += 500.0  # past the budget: the bar stops at it
        bar.advance()
        assert bar._bar.n == 120.0 and bar.step == 1235
        bar.close()
    finally:
        progress.time.perf_counter = real


def test_a_disabled_bar_still_counts():
    bar = Progress(10, 0, 1.0, enabled=False)
    bar.advance(3)
    bar.postfix(x="1")
    bar.close()
    assert bar.step == 3
