"""The press axis tracks its move: the axis's acceptance criteria, as its engineer would write them."""

from pathlib import Path

from ehservo.testing import assert_always, assert_settles

AXIS = Path(__file__).parent / "scenarios" / "press_axis.toml"


def test_ppnarc_settles_inside_20_um_within_its_settling_time_and_stays(ehservo_run):
    run = ehservo_run(AXIS, controller="C1")
    assert_settles(run, "abs_e", "<", 20e-6, within=1.0)


def test_the_pid_holds_half_a_millimetre_once_the_move_is_under_way(ehservo_run):
    run = ehservo_run(AXIS, controller="PID")
    assert_always(run, "abs_e", "<", 0.5e-3, during=(1.0, 8.0))


def test_neither_chamber_falls_below_one_bar(ehservo_run):
    # The cavitation margin of the axis: a chamber under 1 bar (absolute) would draw air out of the oil.
    for controller in ("C1", "PID"):
        run = ehservo_run(AXIS, controller=controller)
        assert_always(run, "p1", ">", 1e5)
        assert_always(run, "p2", ">", 1e5)


def test_the_accepted_metrics_hold(ehservo_run, ehservo_baseline):
    # baselines/test_tracking/… were written by `pytest --ehservo-rebaseline` when the axis was accepted;
    # 0.1 % allows another platform's arithmetic and nothing more.
    run = ehservo_run(AXIS, controller="C1")
    ehservo_baseline.check_metrics(run, ["max_abs_e", "rms_e", "diverged"], rtol=1e-3)
