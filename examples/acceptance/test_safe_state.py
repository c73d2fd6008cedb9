"""A device that lies drives the valve to its safe state: the fault latches, the valve RPDO commands DISABLED
with the spool centred from that period on, and nothing re-arms it. On the simulated rig (the controller node
of ehservo-rt against the simulated devices, in simulated time) and over SocketCAN in the VM."""

import pytest

from ehservo.testing import assert_always, assert_eventually, assert_response


def test_a_frozen_position_sensor_latches_and_the_valve_goes_safe_within_one_period(ehservo_rig):
    run = ehservo_rig(duration_s=1.0, faults=["freeze:position_sensor@0.5"])
    period = run.metrics["period_s"]
    t_running = assert_eventually(run, "phase", "==", "running").extra["first_t"]
    latched = assert_response(run, ("faults", ">", 0), ("rpdo_safe", "==", 1), within=period)
    t_fault = latched.extra["edges"][0]
    end = float(run.t[-1])
    assert_always(run, "rpdo_safe", "==", 0, during=(t_running, t_fault - period))  # until then it was driven
    assert_always(run, "faults", ">", 0, during=(t_fault, end))  # latched: nobody re-armed it
    assert_always(run, "rpdo_safe", "==", 1, during=(t_fault + period, end))
    assert_eventually(run, "valve", "==", "DISABLED", during=(t_fault, end))


@pytest.mark.ehservo_vcan
def test_over_socketcan_a_nan_pressure_latches_and_the_valve_goes_safe(ehservo_vcan):
    run = ehservo_vcan(duration_s=6.0, faults=["implausible:pressure_p1=nan@4"])
    assert run.metrics["controller_exit"] == 5  # ehservo-rt's exit code of a latched fault
    assert_eventually(run, "phase", "==", "running")
    # The VM's 25 Hz rig: the fault is seen in the tick its sample arrives, the RPDO of the next SYNC is safe.
    assert_response(run, ("faults", ">", 0), ("rpdo_safe", "==", 1), within=2 * run.metrics["period_s"])
    assert_eventually(run, "valve", "==", "DISABLED")
