#include <memory>

#include "bind.hpp"
#include "ehservo/sim/batch_runner.hpp"
#include "ehservo/sim/scenario.hpp"
#include "ehservo/sim/trace_budget.hpp"

namespace ehservo::python {
namespace {

struct SimulationResult {
  Trace trace;
  RunMetrics metrics;
  std::string controller;
  std::string label;
};

py::object value_or_none(Scalar x) { return std::isfinite(x) ? py::object(py::float_(x)) : py::object(py::none()); }

// The README's metric keys, in the order reports print them (metrics.py), then the whole run's.
py::dict metrics_dict(const RunMetrics& m, bool diverged, Scalar diverged_at_s) {
  py::dict d;
  d["max_abs_e"] = value_or_none(m.max_abs_e);
  d["mean_e"] = value_or_none(m.mean_e);
  d["mean_abs_e"] = value_or_none(m.mean_abs_e);
  d["rms_e"] = value_or_none(m.rms_e);
  d["std_e"] = value_or_none(m.std_e);
  d["max_abs_u"] = value_or_none(m.max_abs_u);
  d["rms_u"] = value_or_none(m.rms_u);
  d["funnel_violation_share"] = value_or_none(m.funnel_violation_share);
  d["settle_time_s"] = value_or_none(m.settle_time_s);
  d["diverged"] = diverged;
  // Beyond the README's columns: the window they cover, then over the whole run.
  d["window_start_s"] = value_or_none(m.window_start_s);
  d["window_end_s"] = value_or_none(m.window_end_s);
  d["run_max_abs_e"] = value_or_none(m.run_max_abs_e);
  d["run_max_abs_u"] = value_or_none(m.run_max_abs_u);
  d["saturated_share"] = value_or_none(m.saturated_share);
  d["diverged_at_s"] = diverged ? py::object(py::float_(diverged_at_s)) : py::object(py::none());
  return d;
}

// The scenario's simulation with the caller's trace options in place of the file's.
CaseConfig with_trace(const CaseConfig& c, std::optional<bool> trace, std::optional<int> trace_every) {
  CaseConfig copy = c;
  if (trace) copy.simulation.trace = *trace;
  if (trace_every) {
    if (*trace_every < 1)
      throw py::value_error("trace_every must be at least 1, got " + std::to_string(*trace_every) +
                            " (trace=False keeps no trace)");
    copy.simulation.trace_every = *trace_every;
  }
  return copy;
}

void refuse_if_too_large(const CaseConfig& c, int runs) {
  const std::string why = trace_refusal(c, runs, available_memory_bytes());
  if (!why.empty()) {
    PyErr_SetString(PyExc_MemoryError, (c.source + ": " + why).c_str());
    throw py::error_already_set();
  }
}

}  // namespace

void bind_sim(py::module_& m) {
  m.def(
      "reference_at",
      [](const py::object& config, Scalar t) {
        const Reference r = evaluate(config_of(config).trajectory, t);
        return Vector4(r.x, r.v, r.a, r.j);
      },
      py::arg("config"), py::arg("t_s"), "[x1d_m, v_m_s, a_m_s2, jerk_m_s3] of the scenario's trajectory at t_s.");

  m.def(
      "reference_samples",
      [](const py::object& config) {
        const CaseConfig& c = config_of(config);
        const Scalar h = c.simulation.controller_period_s;
        const Eigen::Index n = c.simulation.samples();
        Eigen::Matrix<Scalar, Eigen::Dynamic, 4, Eigen::RowMajor> out(n, 4);
        ReferenceGrid grid(c.trajectory, h);
        for (Eigen::Index k = 0; k < n; ++k) {
          const Reference r = grid.at(static_cast<Scalar>(k) * h);
          out.row(k) << r.x, r.v, r.a, r.j;
        }
        return out;
      },
      py::arg("config"),
      "samples × [x1d_m, v_m_s, a_m_s2, jerk_m_s3]: the reference simulate() feeds the controllers, sample by sample "
      "(along the run's grid; reference_at evaluates afresh and agrees to the rounding of ωt).");

  m.attr("TRACE_CHANNELS") = [] {
    py::list names;
    for (const char* n : kTraceChannelNames) names.append(n);
    return py::tuple(names);
  }();

  py::class_<SimulationResult>(m, "SimulationResult", "One closed-loop run: the trace and how it ended.")
      .def_readonly("controller", &SimulationResult::controller)
      .def_readonly("label", &SimulationResult::label)
      .def_property_readonly(
          "trace",
          [](py::object self) {
            const SimulationResult& r = self.cast<const SimulationResult&>();
            const Trace& t = r.trace;
            // A read-only view on the C++ buffer, kept alive by this result.
            py::array_t<Scalar> a({static_cast<py::ssize_t>(t.rows_written), py::ssize_t{kTraceChannelCount}},
                                  {py::ssize_t{sizeof(Scalar) * kTraceChannelCount}, py::ssize_t{sizeof(Scalar)}},
                                  t.data.data(), self);
            py::detail::array_proxy(a.ptr())->flags &= ~py::detail::npy_api::NPY_ARRAY_WRITEABLE_;
            return a;
          },
          "rows × TRACE_CHANNELS: samples 0, N, 2N, … (N = trace_every) and, if the run diverged, the sample at "
          "which it did; no rows if the run kept no trace.")
      .def_property_readonly("metrics", [](const SimulationResult& r) {
                               return metrics_dict(r.metrics, r.trace.diverged, r.trace.diverged_at_s);
                             },
                             "The run's metrics, computed as it went (python/ehservo/metrics.py defines each; None "
                             "where a statistic does not exist).")
      .def_property_readonly("trace_every", [](const SimulationResult& r) { return r.trace.every; },
                             "One trace row per this many controller samples; 0: the run kept no trace.")
      .def_property_readonly("diverged", [](const SimulationResult& r) { return r.trace.diverged; })
      .def_property_readonly("diverged_at_s", [](const SimulationResult& r) { return r.trace.diverged_at_s; })
      .def_property_readonly("funnel_clips", [](const SimulationResult& r) { return r.trace.funnel_clips; },
                             "Samples at which the barrier transformation held |e/ρ| at its clip.");

  m.def(
      "simulate",
      [](const py::object& config, const std::string& controller, std::optional<bool> trace,
         std::optional<int> trace_every) {
        const CaseConfig c = with_trace(config_of(config), trace, trace_every);
        const ControllerSpec* spec = c.find(controller);
        if (!spec) throw py::key_error("no controller '" + controller + "' in " + c.source);
        refuse_if_too_large(c, 1);
        auto result = std::make_unique<SimulationResult>();
        result->controller = spec->key;
        result->label = spec->label;
        {
          py::gil_scoped_release release;
          StreamingMetrics metrics;
          result->metrics = run_scenario(c, *spec, result->trace, metrics);
        }
        return result;
      },
      py::arg("config"), py::arg("controller"), py::arg("trace") = py::none(), py::arg("trace_every") = py::none(),
      "Runs the scenario's controller `controller` (a key such as 'C1') over the whole simulation, in C++ with "
      "the GIL released. The metrics are computed as the run goes; the trace keeps one row per `trace_every` "
      "samples, or none with trace=False (both default to the scenario's [simulation] table). Raises "
      "MemoryError, before running, if the trace would not fit in the memory available.");

  m.def(
      "run_batch",
      [](const std::vector<const CaseConfig*>& configs, const std::vector<std::string>& controllers, int threads) {
        if (threads < 1) throw py::value_error("threads must be at least 1, got " + std::to_string(threads));
        if (controllers.empty()) throw py::value_error("no controller to run");
        std::vector<CaseConfig> scenarios;
        std::vector<std::vector<const ControllerSpec*>> specs;
        scenarios.reserve(configs.size());
        for (const CaseConfig* c : configs) {
          if (!c) throw py::type_error("configs must hold CaseConfig objects, not None");
          scenarios.push_back(*c);
          scenarios.back().simulation.trace = false;
        }
        for (const CaseConfig& c : scenarios) {
          specs.emplace_back();
          for (const std::string& key : controllers) {
            const ControllerSpec* spec = c.find(key);
            if (!spec) throw py::key_error("no controller '" + key + "' in " + c.source);
            specs.back().push_back(spec);
          }
        }
        std::vector<BatchRunResult> results;
        {
          py::gil_scoped_release release;
          results = run_batch(scenarios, specs, threads);
        }
        py::list out;
        for (std::size_t i = 0; i < scenarios.size(); ++i) {
          py::dict row;
          for (std::size_t j = 0; j < controllers.size(); ++j) {
            const BatchRunResult& r = results[i * controllers.size() + j];
            row[py::str(controllers[j])] = metrics_dict(r.metrics, r.diverged, r.diverged_at_s);
          }
          out.append(row);
        }
        return out;
      },
      py::arg("configs").none(false), py::arg("controllers"), py::arg("threads") = 1,
      "Runs every controller of `controllers` on every scenario of `configs`, metrics only (no trace), on "
      "`threads` threads (at most one per run, and 256) with the GIL released. Returns one {controller: "
      "metrics} per scenario, in order: the same whatever the number of threads.");

  m.def("available_memory_bytes", &available_memory_bytes,
        "What this process can still allocate (MemAvailable, or its cgroup's limit if lower); 0 if unknown.");

  m.def(
      "trace_refusal",
      [](const py::object& config, int runs) { return trace_refusal(config_of(config), runs, available_memory_bytes()); },
      py::arg("config"), py::arg("runs") = 1,
      "Why `runs` traces of the scenario would not fit in the memory available, or '' if they fit.");
}

}  // namespace ehservo::python
