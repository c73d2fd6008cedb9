"""The simulated test rig: the cylinder behind the CANopen devices of rig.toml.

One concept per module:

* ``simulated_rig``: ``SimulatedRig``, the devices and the plant in lock-step
  with the controller's SYNCs, and its ``RigRecord``;
* ``devices``: which devices there are, where each keeps its process values,
  how a value is coded in its PDO, and the canopen node each one is;
* ``valve``: the valve's CiA 408 device state machine;
* ``eds``: the check of the EDS files against rig.toml;
* ``network``: canopen's Network on the rig's clock, the frames the devices
  accept, the bus log;
* ``faults``: fault specs and the schedule of injected faults;
* ``cli``: ``ehservo rig``.
"""

from ehservo.rig.cli import run_cli
from ehservo.rig.devices import DEVICES, SIGNALS
from ehservo.rig.eds import check_device_eds, check_eds, eds_path
from ehservo.rig.errors import FaultSpecError, RigConfigError, RigError
from ehservo.rig.faults import FAULT_KINDS, FAULT_SPEC_HELP, FaultSchedule, FaultSpec, parse_fault
from ehservo.rig.network import ERROR_BUS_ERROR, ERROR_BUS_OFF, ERROR_CONTROLLER
from ehservo.rig.simulated_rig import RigRecord, SimulatedRig
from ehservo.rig.valve import ValveDsm, ValveState

__all__ = [
    "DEVICES",
    "ERROR_BUS_ERROR",
    "ERROR_BUS_OFF",
    "ERROR_CONTROLLER",
    "FAULT_KINDS",
    "FAULT_SPEC_HELP",
    "SIGNALS",
    "FaultSchedule",
    "FaultSpec",
    "FaultSpecError",
    "RigConfigError",
    "RigError",
    "RigRecord",
    "SimulatedRig",
    "ValveDsm",
    "ValveState",
    "check_device_eds",
    "check_eds",
    "eds_path",
    "parse_fault",
    "run_cli",
]
