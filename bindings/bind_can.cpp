#include "bind.hpp"
#include "ehservo/can/controller_node.hpp"
#include "ehservo/config/rig_file.hpp"

namespace ehservo::python {
namespace {

CanFrame frame_from(std::uint32_t id, const py::bytes& data, bool error, bool remote, bool extended,
                    std::optional<int> dlc) {
  const std::string d = data;
  if (d.size() > 8) throw py::value_error("a classic CAN frame carries at most 8 data bytes, got " + std::to_string(d.size()));
  const int n = dlc.value_or(static_cast<int>(d.size()));
  if (n < 0 || n > 8) throw py::value_error("dlc must lie in [0, 8], got " + std::to_string(n));
  if (!extended && !error && id > 0x7FF) throw py::value_error("an 11-bit identifier must be <= 0x7FF");
  CanFrame f;
  f.id = id;
  f.dlc = static_cast<std::uint8_t>(n);
  f.error = error;
  f.remote = remote;
  f.extended = extended;
  for (std::size_t i = 0; i < d.size(); ++i) f.data[i] = static_cast<std::uint8_t>(d[i]);
  return f;
}

py::bytes frame_data(const CanFrame& f) {
  return py::bytes(reinterpret_cast<const char*>(f.data.data()), f.remote ? 0 : f.dlc);
}

py::list frames_list(const NodeFrames& frames) {
  py::list out;
  for (const CanFrame& f : frames) out.append(f);
  return out;
}

}  // namespace

void bind_can(py::module_& m) {
  py::class_<CanFrame>(m, "CanFrame", "A classic CAN frame: 11- or 29-bit id, up to 8 data bytes.")
      .def(py::init(&frame_from), py::arg("id"), py::arg("data") = py::bytes(), py::arg("error") = false,
           py::arg("remote") = false, py::arg("extended") = false, py::arg("dlc") = py::none())
      .def_readonly("id", &CanFrame::id)
      .def_property_readonly("dlc", [](const CanFrame& f) { return int(f.dlc); })
      .def_property_readonly("data", &frame_data)
      .def_readonly("error", &CanFrame::error)
      .def_readonly("remote", &CanFrame::remote)
      .def_readonly("extended", &CanFrame::extended)
      .def("__repr__", [](const CanFrame& f) {
        char buf[64];
        std::snprintf(buf, sizeof buf, "CanFrame(id=0x%03X, dlc=%d%s)", f.id, f.dlc, f.error ? ", error" : "");
        std::string s = buf;
        return s;
      });

  m.def("spool_counts", &cia408::spool_counts, py::arg("u"), py::arg("full_scale"),
        "The valve's spool setpoint 0x6300.1 for command u: INT16, 16384 = 100 % = full_scale, clamped to ±100 %.");

  m.attr("NODE_FAULTS") = [] {
    py::list names;
    for (const NodeFaultInfo& f : kNodeFaults) names.append(f.name);
    return py::tuple(names);
  }();

  // The names of the node's phases and of the valve's states, in code order, as telemetry writes them.
  m.attr("NODE_PHASES") = [] {
    py::list names;
    for (int p = 0; p <= static_cast<int>(NodePhase::kEscalated); ++p) names.append(name(static_cast<NodePhase>(p)));
    return py::tuple(names);
  }();
  m.attr("VALVE_STATES") = [] {
    py::list names;
    for (int v = 0; v <= static_cast<int>(cia408::ValveState::kUnknown); ++v)
      names.append(cia408::name(static_cast<cia408::ValveState>(v)));
    return py::tuple(names);
  }();

  using ControllerNode = ehservo::ControllerNode<AnyController>;
  py::class_<ControllerNode>(m, "ControllerNode",
                             "The controller as a CANopen NMT master and SYNC producer (can/controller_node.hpp).")
      .def(py::init(&make_controller_node), py::arg("rig"))
      .def(py::init(&make_excitation_node), py::arg("rig"), py::arg("excitation"),
           "The node of an excitation run: the plan as its controller, its envelope enforced.")
      .def_property_readonly(
          "excitation_finished",
          [](const ControllerNode& n) {
            const ExcitationCommand* e = n.controller().get_if<ExcitationCommand>();
            return e != nullptr && n.phase() == NodePhase::kRunning && e->finished(n.sample().t_run);
          },
          "An excitation node running past its plan's last step (the hold alone): time to stop().")
      .def("start", &ControllerNode::start, py::arg("t_s"),
           "Arms every timer at t_s and begins from boot-up, once (a later start does nothing); latched faults stay "
           "latched.")
      .def("receive", &ControllerNode::receive, py::arg("frame"), py::arg("t_s"), "Consumes one received frame.")
      .def(
          "tick",
          [](ControllerNode& n, Scalar t) {
            NodeFrames out;
            n.tick(t, out);
            return frames_list(out);
          },
          py::arg("t_s"), "One SYNC period: returns the frames to send, in order.")
      .def("reset_faults", &ControllerNode::reset_faults, py::arg("t_s"),
           "Explicit reset of latched faults, by a person: only in the safe phase with the valve's safe state "
           "confirmed, never after stop() or an escalation; returns whether it was taken. The next tick sends the "
           "error-reset EMCY and starts over from the start-up (the valve confirmed DISABLED, every device reset and "
           "configured again).")
      .def("stop", &ControllerNode::stop,
           "The process is ending: from the next tick the node is safe; safe_confirmed tells once the valve reports "
           "its power stage off in answer, escalated that it did not within supervision.safe_state_periods.")
      .def_property_readonly("safe_confirmed", &ControllerNode::safe_confirmed,
                             "The valve has reported its power stage off in answer to the safe RPDO since the node "
                             "entered the safe phase.")
      .def_property_readonly(
          "confirmed_state", [](const ControllerNode& n) { return cia408::name(n.confirmed_state()); },
          "The valve state that confirmed the safe state (NOT_READY, INIT, DISABLED or FAULT_DISABLED; UNKNOWN: "
          "none yet).")
      .def_property_readonly("escalated", &ControllerNode::escalated,
                             "The valve did not confirm the safe state, or left it: the node sent it NMT Stop and "
                             "produces no SYNC and no heartbeat any more, so that every device's own watchdog trips.")
      .def(
          "configuration_failure",
          [](const ControllerNode& n, const std::string& device) -> py::object {
            const char* names[kNodeDeviceCount] = {"valve", "position_sensor", "pressure_p1", "pressure_p2"};
            for (int d = 0; d < kNodeDeviceCount; ++d) {
              if (device != names[d]) continue;
              const ConfigFailure& f = n.configuration_failure(d);
              if (f.kind == ConfigFailure::kNone) return py::none();
              py::dict out;
              const char* kinds[] = {"none", "mismatch", "abort", "timeout", "boot_time"};
              out["kind"] = kinds[f.kind];
              out["index"] = f.step.index;
              out["subindex"] = f.step.sub;
              out["what"] = f.step.what;
              out["expected"] = f.step.value;
              if (f.kind == ConfigFailure::kMismatch) out["read"] = f.read;
              if (f.kind == ConfigFailure::kAbort) {
                out["abort_code"] = f.abort_code;
                out["abort"] = canopen::sdo_abort_name(f.abort_code);
              }
              return out;
            }
            throw py::key_error("no device '" + device + "'");
          },
          py::arg("device"),
          "How the device's start-up configuration failed (None: it did not): kind (mismatch, abort, timeout, boot_time), "
          "the object, what the rig file expects, and what was read (a mismatch) or the SDO abort code and its name (an "
          "abort).")
      .def("write_failed", &ControllerNode::write_failed,
           "Tells the node a frame could not be sent: latches transport_write.")
      .def("read_failed", &ControllerNode::read_failed,
           "Tells the node a transport read failed: read_error_limit of them in a row latch transport_read.")
      .def_property_readonly("phase", [](const ControllerNode& n) { return name(n.phase()); })
      .def_property_readonly("nmt_state", [](const ControllerNode& n) { return static_cast<int>(n.nmt_state()); },
                             "The node's own NMT state, as its heartbeat sends it (0x00 boot-up, 0x05 operational).")
      .def_property_readonly("error_register", &ControllerNode::error_register,
                             "Object 0x1001: the error register bits of every latched fault.")
      .def_property_readonly("approach",
                             [](const ControllerNode& n) {
                               return py::make_tuple(n.approach().offset_m(), n.approach().duration_s());
                             },
                             "(offset_m, duration_s) of the blend from the start position onto the trajectory.")
      .def_property_readonly("faults",
                             [](const ControllerNode& n) {
                               py::list names;
                               for (int i = 0; i < kNodeFaultCount; ++i)
                                 if (n.faults() & fault_bit(i)) names.append(kNodeFaults[i].name);
                               return names;
                             })
      .def_property_readonly("counters",
                             [](const ControllerNode& n) {
                               const NodeCounters& c = n.counters();
                               py::dict d;
                               d["received"] = c.received;
                               d["sent"] = c.sent;
                               d["dropped"] = c.dropped;
                               d["malformed"] = c.malformed;
                               d["unknown"] = c.unknown;
                               d["error_frames"] = c.error_frames;
                               d["bus_errors"] = c.bus_errors;
                               d["discarded"] = c.discarded;
                               d["device_emcy"] = c.device_emcy;
                               d["read_errors"] = c.read_errors;
                               d["nmt_resets"] = c.nmt_resets;
                               d["nmt_starts"] = c.nmt_starts;
                               d["nmt_stops"] = c.nmt_stops;
                               d["sdo_transfers"] = c.sdo_transfers;
                               d["sdo_stray"] = c.sdo_stray;
                               d["emcy_sent"] = c.emcy_sent;
                               d["faults"] = c.faults;
                               d["syncs"] = c.syncs;
                               d["resets"] = c.resets;
                               py::dict per;
                               for (int i = 0; i < kNodeFaultCount; ++i) per[kNodeFaults[i].name] = c.fault_counts[i];
                               d["fault_counts"] = per;
                               py::dict codes;
                               const char* devices[kNodeDeviceCount] = {"valve", "position_sensor", "pressure_p1",
                                                                        "pressure_p2"};
                               for (int i = 0; i < kNodeDeviceCount; ++i) codes[devices[i]] = c.device_emcy_code[i];
                               d["device_emcy_code"] = codes;
                               return d;
                             })
      .def_property_readonly("sample", [](const ControllerNode& n) {
        const NodeSample& s = n.sample();
        py::dict d;
        d["t_s"] = s.t;
        d["t_run_s"] = s.t_run;
        d["x1d_m"] = s.reference.x;
        d["x1d_dot_m_s"] = s.reference.v;
        d["x1_m"] = s.measurement.position_m;
        d["x2_m_s"] = s.measurement.velocity_m_s;
        d["p1_pa"] = s.measurement.p1_pa;
        d["p2_pa"] = s.measurement.p2_pa;
        d["u"] = s.u;
        d["spool_actual"] = s.spool_actual;
        const ControllerDiagnostics& diag = n.diagnostics();
        d["plan_step"] = diag.plan_step;
        d["rho_m"] = diag.rho;  // the funnel ρ(t) of the prescribed-performance laws, 0 for the others
        d["z1"] = diag.z1;
        d["fresh"] = s.fresh;
        d["valve"] = cia408::name(s.valve);
        return d;
      });
}

}  // namespace ehservo::python
