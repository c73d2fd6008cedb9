// config/excitation_file.hpp: the shipped plan loads against rig.toml, and
// each refusal of a plan that cannot run safely names its key. Bad plans are
// the shipped text edited in memory, one violation at a time.
#include "ehservo/config/excitation_file.hpp"

#include <doctest/doctest.h>

#include <fstream>
#include <sstream>
#include <string>

#include "test_support.hpp"

using namespace ehservo;

namespace {

const std::string kRig = std::string(EHSERVO_CONFIG_DIR) + "/rig/";

const RigConfig& rig() {
  static const RigConfig r = *load_rig_file(kRig + "rig.toml").config;
  return r;
}

const std::string& plan_text() {
  static const std::string text = [] {
    std::ifstream in(kRig + "excitation.toml", std::ios::binary);
    std::ostringstream s;
    s << in.rdbuf();
    return s.str();
  }();
  return text;
}

using ehservo_test::replaced;

ExcitationLoadResult load(const std::string& text, const ConfigOverrides& overrides = {}) {
  return load_excitation_text(text, "edited.toml", rig(), overrides);
}

std::string issues_of(const ExcitationLoadResult& r) {
  std::string s;
  for (const auto& i : r.issues) s += "  " + i.str() + "\n";
  return s;
}

bool has_issue(const ExcitationLoadResult& r, const std::string& key, const std::string& fragment) {
  for (const auto& i : r.issues)
    if (i.key == key && i.message.find(fragment) != std::string::npos && i.file == "edited.toml") return true;
  return false;
}

#define CHECK_REFUSED(result, key, fragment)                  \
  do {                                                        \
    const ExcitationLoadResult& r_ = (result);                \
    INFO("issues:\n", issues_of(r_));                         \
    CHECK_FALSE(r_.config.has_value());                       \
    CHECK(has_issue(r_, key, fragment));                      \
  } while (0)

}  // namespace

TEST_CASE("excitation.toml: the shipped plan loads against rig.toml, its window the stops less the margin") {
  const ExcitationLoadResult r = load_excitation_file(kRig + "excitation.toml", rig());
  INFO(issues_of(r));
  REQUIRE(r.config.has_value());
  const ExcitationConfig& c = *r.config;
  CHECK(c.plan.step_count == 3);
  CHECK(c.plan.steps[0].kind == ExcitationStepKind::kDirectionCheck);
  CHECK(c.plan.steps[2].signal.kind == ExcitationKind::kPrbs);
  CHECK(c.envelope.enabled);
  CHECK(c.envelope.position_min_m == doctest::Approx(-0.08));
  CHECK(c.envelope.position_max_m == doctest::Approx(0.08));
  CHECK(c.plan.command_max == c.envelope.command_max);
  CHECK(c.plan.duration_s() == doctest::Approx(0.8 + 20 + 10));
}

TEST_CASE("excitation.toml: a band the loop's period cannot excite is refused") {
  CHECK_REFUSED(load(replaced(plan_text(), "band_hz = [0.5, 40.0]", "band_hz = [0.5, 250.0]")), "steps[1].band_hz[1]",
                "exceeds what the loop's period can excite");
  CHECK_REFUSED(load(replaced(plan_text(), "band_hz = [0.5, 40.0]", "band_hz = [40.0, 0.5]")), "steps[1].band_hz[0]",
                "must be <");
  CHECK_REFUSED(load(replaced(plan_text(), "band_hz = [0.5, 40.0]", "band_hz = [0.05, 40.0]")), "steps[1].band_hz[0]",
                "two cycles");
}

TEST_CASE("excitation.toml: an amplitude that cannot fit the window is refused before anything moves") {
  // Closed loop: 5 / kp = 50 mm of proportional band against 40 mm, half the way to the edge.
  CHECK_REFUSED(load(replaced(plan_text(), "amplitude_extend = 0.45", "amplitude_extend = 8.0"),
                     {{"envelope.command_max", "10.0"}}),
                "steps[1].amplitude_extend", "proportional band");
  // Closed loop, beyond the command limit with the hold's share.
  CHECK_REFUSED(load(replaced(plan_text(), "amplitude_extend = 0.45", "amplitude_extend = 2.0")),
                "steps[1].amplitude_extend", "must be <= envelope.command_max");
  // Open loop: 0.25 m/s for 1 s of one sign (0.5 Hz) is 250 mm, the window's half is 80 mm.
  CHECK_REFUSED(load(replaced(plan_text(), "loop = \"closed\"", "loop = \"open\"")), "steps[1].amplitude_extend",
                "open loop, the piston may move");
  // The direction check's pulses at the velocity cap.
  CHECK_REFUSED(load(plan_text(), {{"envelope.margin_m", "0.03"}}), "steps[0].pulse_s", "more than half the window");
}

TEST_CASE("excitation.toml: each bad envelope value is named") {
  CHECK_REFUSED(load(plan_text(), {{"envelope.margin_m", "0.1"}}), "envelope.margin_m", "leaves no window");
  CHECK_REFUSED(load(plan_text(), {{"envelope.margin_m", "0.0"}}), "envelope.margin_m", "> 0");
  // The stopping distance at 0.25 m/s: 2 ms of periods and 11.4 ms of the 80 Hz spool's closing (3.35 mm), and
  // 1.79 mm on the oil spring at its softest 22.2 Hz: 5.13 mm.
  CHECK_REFUSED(load(plan_text(), {{"envelope.margin_m", "0.005"}}), "envelope.margin_m",
                "less than the stopping distance at velocity_max_m_s = 0.25 m/s: 0.00513");
  const ExcitationLoadResult just = load(plan_text(), {{"envelope.margin_m", "0.0052"}});
  INFO(issues_of(just));
  CHECK(just.issues.empty());
  CHECK_REFUSED(load(plan_text(), {{"envelope.velocity_max_m_s", "1.5"}}), "envelope.margin_m",
                "less than the stopping distance at velocity_max_m_s = 1.5 m/s");
  CHECK_REFUSED(load(plan_text(), {{"envelope.end_stop_max_m", "0.5"}}), "envelope.end_stop_max_m",
                "position sensor's plausible range");
  CHECK_REFUSED(load(plan_text(), {{"envelope.pressure_max_pa", "5e7"}}), "envelope.pressure_max_pa",
                "transducers' plausible range");
  CHECK_REFUSED(load(plan_text(), {{"envelope.pressure_min_pa", "-2e5"}}), "envelope.pressure_min_pa", "vacuum");
  CHECK_REFUSED(load(plan_text(), {{"envelope.pressure_max_pa", "5e4"}}), "envelope.pressure_min_pa",
                "must be < pressure_max_pa");
  CHECK_REFUSED(load(plan_text(), {{"envelope.command_max", "12.0"}}), "envelope.command_max",
                "valve.full_scale_command");
  CHECK_REFUSED(load(plan_text(), {{"envelope.velocity_max_m_s", "0.0"}}), "envelope.velocity_max_m_s", "> 0");
  CHECK_REFUSED(load(plan_text(), {{"hold.centre_m", "0.09"}}), "hold.centre_m", "must lie in");
  CHECK_REFUSED(load(plan_text(), {{"envelope.speed", "1.0"}}), "envelope.speed", "override of a key");
}

TEST_CASE("excitation.toml: the steps' shape: a direction check first and only first, known kinds and keys") {
  CHECK_REFUSED(load(replaced(plan_text(), "kind = \"direction_check\"", "kind = \"chirp\"")), "steps[0].kind",
                "the first step must be the direction_check");
  CHECK_REFUSED(load(replaced(plan_text(), "kind = \"prbs\"", "kind = \"direction_check\"")), "steps[2].kind",
                "only the first step");
  CHECK_REFUSED(load(replaced(plan_text(), "kind = \"prbs\"", "kind = \"sweep\"")), "steps[2].kind",
                "is not one of");
  CHECK_REFUSED(load(replaced(plan_text(), "loop = \"closed\"", "loop = \"half\"")), "steps[1].loop",
                "is not one of");
  CHECK_REFUSED(load(replaced(plan_text(), "lines = 16", "lines = 16\nline = 3")), "steps[1].line", "unknown key");
  CHECK_REFUSED(load(replaced(plan_text(), "seed = 7", "seed = 0")), "steps[2].seed", "must be >= 1");
  CHECK_REFUSED(load(replaced(plan_text(), "[[steps]]", "[[stepz]]")), "stepz", "unknown key");
  CHECK_REFUSED(load("schema_version = 2\n"), "schema_version", "not supported");
}
