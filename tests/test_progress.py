"""ehservo.progress: a bar in a terminal, rate-limited plain lines anywhere else, and always a last line."""

from __future__ import annotations

import io

from ehservo.progress import Progress


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_in_a_log_a_line_at_most_every_interval_and_one_at_the_end():
    out, clock = io.StringIO(), Clock()
    bar = Progress(100, out, "runs", "robustness PID", every_s=10.0, clock=clock)
    for t, n in ((3.0, 10), (9.9, 10), (10.0, 20), (15.0, 10), (19.9, 10), (21.0, 10)):
        clock.t = 100.0 + t
        bar.advance(n)
    clock.t = 100.0 + 22.0
    bar.close()
    bar.close()  # once only
    assert out.getvalue().splitlines() == [
        "robustness PID: 40/100 runs (40 %), 4 runs/s, 15 s left",  # at 10 s: 40 done at 4/s, 60 to go
        "robustness PID: 70/100 runs (70 %), 3.33 runs/s, 9 s left",  # at 21 s: not at 15 or 19.9, too soon
        "robustness PID: 70/100 runs (70 %), in 22 s, 3.18 runs/s",
    ]


def test_a_note_rides_with_its_line_and_a_trial_is_one_step():
    out, clock = io.StringIO(), Clock()
    bar = Progress(20, out, "trials", "tuning C1", every_s=5.0, clock=clock)
    clock.t += 6.0
    bar.trial(1, 2.5e-4, 2.5e-4)
    assert out.getvalue() == "tuning C1: 1/20 trials (5 %), 0.167 trials/s, 1 min 54 s left; trial 1: 0.00025, best 0.00025\n"


def test_in_a_terminal_the_bar_and_no_lines():
    out = Terminal()
    with Progress(8, out, "periods", "excitation") as bar:
        for _ in range(8):
            bar.advance()
    text = out.getvalue()
    assert "\r" in text and "excitation" in text and "8/8" in text
    assert "\n" not in text.rstrip("\n")  # redrawn in place, not one line per update


def test_a_job_that_fails_says_it_stopped_not_that_it_is_done():
    out, clock = io.StringIO(), Clock()
    try:
        with Progress(10, out, "runs", "montecarlo", clock=clock) as bar:
            bar.advance(4)
            clock.t += 2.0
            raise RuntimeError("a worker died")
    except RuntimeError:
        pass
    assert out.getvalue() == "montecarlo: 4/10 runs (40 %), stopped after 2 s\n"


def test_without_an_output_nothing_is_written_and_nothing_fails():
    bar = Progress(3, None)
    bar.advance(3, "note")
    bar.close()
    assert bar.done == 3
