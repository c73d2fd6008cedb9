"""PPNARC keeps the error inside its prescribed funnel |e| < ρ(t) on the nominal axis and on plants drawn from
the axis's parameter box (θ's intervals at the nominal load), with the load's mass ±20 % (which moves every θ by
m/m′, beyond the box as written) and the disturbances' amplitudes and phases."""

from pathlib import Path

import pytest

from ehservo.testing import assert_in_funnel, in_funnel

AXIS = Path(__file__).parent / "scenarios" / "press_axis.toml"
BOX = ("friction", "bulk_modulus", "leakage", "valve_gain", "mass", "disturbance")


def test_ppnarc_stays_in_its_funnel(ehservo_run):
    verdict = assert_in_funnel(ehservo_run(AXIS, controller="C1"))
    assert verdict.margin > 0  # the signed margin: how close |e| came to ρ, in metres


@pytest.mark.ehservo_plants(AXIS, count=4, seed=11, vary=BOX, margin=0.0)
def test_ppnarc_stays_in_its_funnel_on_plants_of_the_box(ehservo_plant, ehservo_run):
    run = ehservo_run(AXIS, controller="C1", overrides=ehservo_plant.overrides)
    assert_in_funnel(run)


def test_the_pid_has_no_funnel_to_hold(ehservo_run):
    # A controller without a prescribed performance has no ρ: the check is UNTESTED, not a pass.
    verdict = in_funnel(ehservo_run(AXIS, controller="PID"))
    assert verdict.outcome.name == "UNTESTED"
