// config/scenario_file.hpp: the scenario loader and validator. Bad files are made by
// editing the text of case1.toml in memory, one violation at a time, then
// all at once.
#include "ehservo/config/scenario_file.hpp"

#include <doctest/doctest.h>

#include <fstream>
#include <sstream>
#include <string>

#include "test_support.hpp"

using namespace ehservo;

namespace {

const std::string kCases = std::string(EHSERVO_CONFIG_DIR) + "/cases/";
const char* const kFile = "edited_case1.toml";

std::string read_text(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  REQUIRE_MESSAGE(in.good(), "cannot open ", path);
  std::ostringstream s;
  s << in.rdbuf();
  return s.str();
}

const std::string& case1_text() {
  static const std::string text = read_text(kCases + "case1.toml");
  return text;
}

using ehservo_test::replaced;

std::string all_issues(const LoadResult& r) {
  std::string s;
  for (const auto& i : r.issues) s += "  " + i.str() + "\n";
  return s;
}

// The issue with this key whose message contains `fragment`, if any.
const ConfigIssue* find_issue(const LoadResult& r, const std::string& key, const std::string& fragment = "") {
  for (const auto& i : r.issues)
    if (i.key == key && i.message.find(fragment) != std::string::npos) return &i;
  return nullptr;
}

// `result` may be a temporary: it is bound to a reference (and so kept
// alive) for the whole check.
#define CHECK_ISSUE(result, key, fragment)                                                  \
  do {                                                                                      \
    const LoadResult& check_issue_result_ = (result);                                       \
    INFO("issues:\n", all_issues(check_issue_result_));                                     \
    CHECK_FALSE(check_issue_result_.config.has_value());                                    \
    const ConfigIssue* issue_ = find_issue(check_issue_result_, (key), (fragment));         \
    CHECK_MESSAGE(issue_ != nullptr, "no issue for key ", (key), " with '", (fragment), "'"); \
    if (issue_) CHECK(issue_->file == std::string(kFile));                                  \
  } while (0)

LoadResult load_edited(const std::string& text, const ConfigOverrides& overrides = {}) {
  return load_case_text(text, kFile, overrides);
}

// The text has exactly these issues: no config, and each key reported.
void check_rejected(const LoadResult& r) {
  INFO("issues:\n", all_issues(r));
  CHECK_FALSE(r.config.has_value());
  CHECK_FALSE(r.issues.empty());
}

int line_of(const std::string& text, const std::string& fragment) {
  const auto at = text.find(fragment);
  REQUIRE(at != std::string::npos);
  int line = 1;
  for (std::size_t i = 0; i < at; ++i) line += text[i] == '\n';
  return line;
}

const PpnarcGains& ppnarc(const CaseConfig& c, const std::string& key) {
  const ControllerSpec* s = c.find(key);
  REQUIRE_MESSAGE(s != nullptr, "no controller ", key);
  REQUIRE(std::holds_alternative<PpnarcGains>(s->gains));
  return std::get<PpnarcGains>(s->gains);
}

}  // namespace

TEST_CASE("config: the three shipped case files load with zero issues") {
  for (const char* name : {"case1.toml", "case2.toml", "case3.toml"}) {
    CAPTURE(name);
    const LoadResult r = load_case_file(kCases + name);
    INFO("issues:\n", all_issues(r));
    CHECK(r.issues.empty());
    REQUIRE(r.config.has_value());
    const CaseConfig& c = *r.config;
    CHECK(c.source == kCases + name);
    CHECK(c.plant.mass_kg == 100.0);
    CHECK(c.plant.area_a1_m2 == 3e-3);
    CHECK(c.simulation.controller_period_s == 1e-4);
    CHECK(c.find("C1") != nullptr);
    CHECK(c.find("PID") != nullptr);
  }
  const CaseConfig c1 = *load_case_file(kCases + "case1.toml").config;
  const CaseConfig c2 = *load_case_file(kCases + "case2.toml").config;
  const CaseConfig c3 = *load_case_file(kCases + "case3.toml").config;
  CHECK(c1.trajectory.kind == TrajectoryKind::kCosine);
  CHECK(c2.trajectory.kind == TrajectoryKind::kRampedSine);
  CHECK(c1.initial_state.position_m == 0.015);
  CHECK(c1.controllers.size() == 4);
  CHECK(c2.controllers.size() == 5);
  CHECK(c2.find("C2")->kind == ControllerKind::kArcEsoNn);
  CHECK(c3.plant.bulk_modulus_pa == 7e8);
  CHECK(c3.plant.valve.saturation);
  CHECK(c3.plant.position_noise.enabled);
  CHECK(c3.parameter_box.min[3] == 12.0);
  // Each case's nominal θ lies in its projection box (READING.md's check of
  // the exponents).
  for (const CaseConfig* c : {&c1, &c2, &c3}) CHECK(c->parameter_box.contains(c->plant.theta()));
}

TEST_CASE("config: a missing file is an issue, not an exception") {
  const LoadResult r = load_case_file(kCases + "no_such_case.toml");
  CHECK_FALSE(r.config.has_value());
  REQUIRE(r.issues.size() == 1);
  CHECK(r.issues[0].message.find("cannot be opened") != std::string::npos);
}

TEST_CASE("config: an unknown key is rejected, naming the key and its line") {
  const std::string text = replaced(case1_text(), "mass_kg = 100.0\n", "mass_kg = 100.0\nbogus_gain = 1.0\n");
  const LoadResult r = load_edited(text);
  check_rejected(r);
  CHECK_ISSUE(r, "plant.bogus_gain", "unknown key");
  CHECK_ISSUE(r, "plant.bogus_gain", "(line " + std::to_string(line_of(text, "bogus_gain")) + ")");
  CHECK(r.issues.size() == 1);
  // Also at the top level and in a nested table.
  CHECK_ISSUE(load_edited(case1_text() + "\n[bogus_section]\nx = 1\n"), "bogus_section", "unknown key");
  CHECK_ISSUE(load_edited(replaced(case1_text(), "gain_a = 2.0\n", "gain_a = 2.0\ngain_d = 1.0\n")),
              "controllers.C1.network.activation.gain_d", "unknown key");
}

TEST_CASE("config: a missing key or table is rejected, naming it") {
  const LoadResult r = load_edited(replaced(case1_text(), "viscous_friction_n_s_per_m = 150.0\n", ""));
  check_rejected(r);
  CHECK_ISSUE(r, "plant.viscous_friction_n_s_per_m", "missing key");
  CHECK(r.issues.size() == 1);
  CHECK_ISSUE(load_edited(replaced(case1_text(), "[metrics]\nwindow_s = 5.0\n", "")), "metrics", "missing table");
  CHECK_ISSUE(load_edited(replaced(case1_text(), "eta3_s = 0.01\n", "")), "controllers.C1.eta3_s", "missing key");
  CHECK_ISSUE(load_edited(replaced(case1_text(), "schema_version = 1\n", "")), "schema_version", "missing key");
}

TEST_CASE("config: a value of the wrong type is rejected, naming the key") {
  CHECK_ISSUE(load_edited(replaced(case1_text(), "bulk_modulus_pa = 2e8", "bulk_modulus_pa = \"2e8\"")),
              "plant.bulk_modulus_pa", "expected a number, got a string");
  CHECK_ISSUE(load_edited(replaced(case1_text(), "plant_substeps = 1", "plant_substeps = 1.5")),
              "simulation.plant_substeps", "expected an integer");
  CHECK_ISSUE(load_edited(replaced(case1_text(), "networks = true", "networks = 1")), "controllers.C1.networks",
              "expected true or false");
  CHECK_ISSUE(load_edited(replaced(case1_text(), "kind = \"cosine\"", "kind = \"square\"")), "trajectory.kind",
              "not one of");
  CHECK_ISSUE(load_edited(replaced(case1_text(), "theta_min = [1.3, 1.7e6, 1e-5, 0.12]", "theta_min = [1.3, 1.7e6, 1e-5]")),
              "parameter_box.theta_min", "array of 4");
  CHECK_ISSUE(load_edited(replaced(case1_text(), "theta_min = [1.3,", "theta_min = [\"1.3\",")),
              "parameter_box.theta_min", "element 0 is not a number");
  CHECK_ISSUE(load_edited(replaced(case1_text(), "seed = 1", "seed = -1")), "plant.position_noise.seed",
              "non-negative integer");
  CHECK_ISSUE(load_edited(replaced(case1_text(), "[simulation]\n", "simulation = 3\n[simulation_]\n")), "simulation",
              "expected a table");
}

TEST_CASE("config: NaN and infinity are rejected, naming the key") {
  const LoadResult r = load_edited(replaced(case1_text(), "mass_kg = 100.0", "mass_kg = nan"));
  check_rejected(r);
  CHECK_ISSUE(r, "plant.mass_kg", "finite");
  CHECK(r.issues.size() == 1);  // the NaN is not also reported as "not > 0"
  CHECK_ISSUE(load_edited(replaced(case1_text(), "area_a2_m2 = 1.6e-3", "area_a2_m2 = inf")), "plant.area_a2_m2",
              "finite");
  CHECK_ISSUE(load_edited(replaced(case1_text(), "amplitude = 0.4", "amplitude = -inf")), "disturbances.d1_m_s2.amplitude",
              "finite");
  CHECK_ISSUE(load_edited(replaced(case1_text(), "theta_max = [1.7,", "theta_max = [nan,")), "parameter_box.theta_max",
              "must be finite");
}

TEST_CASE("config: a negative mass or area is rejected, naming the key") {
  const LoadResult m = load_edited(replaced(case1_text(), "mass_kg = 100.0", "mass_kg = -100.0"));
  check_rejected(m);
  CHECK_ISSUE(m, "plant.mass_kg", "must be > 0");
  CHECK_ISSUE(load_edited(replaced(case1_text(), "mass_kg = 100.0", "mass_kg = 0.0")), "plant.mass_kg", "must be > 0");
  CHECK_ISSUE(load_edited(replaced(case1_text(), "area_a1_m2 = 3e-3", "area_a1_m2 = -3e-3")), "plant.area_a1_m2",
              "must be > 0");
  // The controller's model is checked as well (its second occurrence).
  const std::string model_area = "[controller_model]           # what the controllers know: geometry and mass\n"
                                 "mass_kg = 100.0\narea_a1_m2 = 3e-3\narea_a2_m2 = 1.6e-3";
  CHECK_ISSUE(load_edited(replaced(case1_text(), model_area,
                                   replaced(model_area, "area_a2_m2 = 1.6e-3", "area_a2_m2 = -1.6e-3"))),
              "controller_model.area_a2_m2", "must be > 0");
}

TEST_CASE("config: rho0_m <= rho_inf_m is rejected, once for a base and the controllers that copy it") {
  const LoadResult r = load_edited(replaced(case1_text(), "rho_inf_m = 0.0002", "rho_inf_m = 0.01"));
  check_rejected(r);
  CHECK_ISSUE(r, "controllers.C1.performance.rho0_m", "must be > rho_inf_m");
  // C2 and C3 inherit C1's performance function through `base`: C1's problem, reported there alone.
  CHECK(r.issues.size() == 1);
  CHECK_ISSUE(load_edited(replaced(case1_text(), "rho_inf_m = 0.0002", "rho_inf_m = 0.02")),
              "controllers.C1.performance.rho0_m", "must be > rho_inf_m");
}

TEST_CASE("config: |e(0)| >= rho0 is rejected (Remark 1), and |e(0)| < rho0 is not") {
  // x1d(0) = 0.02 m (cosine), ρ0 = 0.01 m.
  const LoadResult at_edge = load_edited(replaced(case1_text(), "position_m = 0.015", "position_m = 0.01"));
  check_rejected(at_edge);  // |e(0)| = 0.01 = ρ0: the inequality is strict
  CHECK_ISSUE(at_edge, "controllers.C1.performance.rho0_m", "Remark 1");
  const LoadResult beyond = load_edited(replaced(case1_text(), "position_m = 0.015", "position_m = 0.031"));
  CHECK_ISSUE(beyond, "controllers.C1.performance.rho0_m", "Remark 1");
  // Inside the funnel on either side: accepted.
  for (const char* inside : {"position_m = 0.0101", "position_m = 0.0299"}) {
    CAPTURE(inside);
    const LoadResult ok = load_edited(replaced(case1_text(), "position_m = 0.015", inside));
    INFO("issues:\n", all_issues(ok));
    CHECK(ok.issues.empty());
  }
}

TEST_CASE("config: theta_min > theta_max is rejected, naming the component") {
  const LoadResult r = load_edited(replaced(case1_text(), "theta_min = [1.3, 1.7e6, 1e-5, 0.12]",
                                            "theta_min = [1.3, 1.7e6, 2e-5, 0.12]"));
  check_rejected(r);
  CHECK_ISSUE(r, "parameter_box.theta_min[2]", "must be <= theta_max[2]");
  CHECK(r.issues.size() == 1);
  // Equal bounds are a valid (degenerate) box.
  const LoadResult eq = load_edited(replaced(case1_text(), "theta_min = [1.3,", "theta_min = [1.7,"));
  INFO("issues:\n", all_issues(eq));
  CHECK(eq.issues.empty());
}

TEST_CASE("config: several violations in one file are all reported at once") {
  std::string text = case1_text();
  text = replaced(text, "mass_kg = 100.0", "mass_kg = -100.0");
  text = replaced(text, "area_a1_m2 = 3e-3", "area_a1_m2 = -3e-3");
  text = replaced(text, "bulk_modulus_pa = 2e8", "bulk_modulus_pa = nan");
  text = replaced(text, "viscous_friction_n_s_per_m = 150.0\n", "");
  text = replaced(text, "return_pressure_pa = 0.0\n", "return_pressure_pa = 0.0\nbogus_gain = 1.0\n");
  text = replaced(text, "duration_s = 10.0", "duration_s = \"ten\"");
  text = replaced(text, "theta_min = [1.3,", "theta_min = [1.8,");
  text = replaced(text, "position_m = 0.015", "position_m = 0.035");
  text = replaced(text, "rho_inf_m = 0.0002", "rho_inf_m = 0.05");
  const LoadResult r = load_edited(text);
  check_rejected(r);
  CHECK_ISSUE(r, "plant.mass_kg", "> 0");
  CHECK_ISSUE(r, "plant.area_a1_m2", "> 0");
  CHECK_ISSUE(r, "plant.bulk_modulus_pa", "finite");
  CHECK_ISSUE(r, "plant.viscous_friction_n_s_per_m", "missing key");
  CHECK_ISSUE(r, "plant.bogus_gain", "unknown key");
  CHECK_ISSUE(r, "simulation.duration_s", "expected a number");
  CHECK_ISSUE(r, "parameter_box.theta_min[0]", "theta_max[0]");
  CHECK_ISSUE(r, "controllers.C1.performance.rho0_m", "Remark 1");
  CHECK_ISSUE(r, "controllers.C1.performance.rho0_m", "rho_inf_m");
  CHECK(r.issues.size() >= 9);
}

TEST_CASE("config: a TOML syntax error is reported with its line") {
  const std::string text = replaced(case1_text(), "k1 = 18.0", "k1 = = 18.0");
  const int line = line_of(text, "k1 = = 18.0");
  const LoadResult r = load_edited(text);
  check_rejected(r);
  REQUIRE(r.issues.size() == 1);
  INFO(r.issues[0].str());
  CHECK(r.issues[0].file == kFile);
  CHECK(r.issues[0].key.rfind("line " + std::to_string(line) + ",", 0) == 0);
  CHECK(r.issues[0].message.find("syntax") != std::string::npos);
}

TEST_CASE("config: schema_version must be the one this build reads") {
  CHECK_ISSUE(load_edited(replaced(case1_text(), "schema_version = 1", "schema_version = 2")), "schema_version",
              "not supported");
  CHECK_ISSUE(load_edited(replaced(case1_text(), "schema_version = 1", "schema_version = \"1\"")), "schema_version",
              "integer");
  // 0 is not a version this build reads either (the loader uses 0 internally
  // to mean "absent", which must not let an explicit 0 through).
  const LoadResult zero = load_edited(replaced(case1_text(), "schema_version = 1", "schema_version = 0"));
  check_rejected(zero);
  CHECK_ISSUE(zero, "schema_version", "");
}

TEST_CASE("config: base = \"C1\" starts from C1's table and overrides what it sets") {
  const LoadResult r = load_case_file(kCases + "case1.toml");
  REQUIRE(r.config.has_value());
  const CaseConfig& c = *r.config;
  const PpnarcGains& c1 = ppnarc(c, "C1");
  const PpnarcGains& c2 = ppnarc(c, "C2");
  const PpnarcGains& c3 = ppnarc(c, "C3");
  CHECK(c.find("C2")->label == "PPARC");
  CHECK(c.find("C3")->label == "PPRC");
  CHECK(c.find("C2")->kind == ControllerKind::kPpnarc);  // `type` inherited
  // What C2 and C3 set.
  CHECK(c1.arc.networks);
  CHECK(c1.arc.adaptation);
  CHECK_FALSE(c2.arc.networks);
  CHECK(c2.arc.adaptation);
  CHECK_FALSE(c3.arc.networks);
  CHECK_FALSE(c3.arc.adaptation);
  // Everything else is C1's.
  for (const PpnarcGains* g : {&c2, &c3}) {
    CHECK(g->arc.k1 == c1.arc.k1);
    CHECK(g->arc.k2 == c1.arc.k2);
    CHECK(g->arc.k3 == c1.arc.k3);
    CHECK(g->arc.rate_theta == c1.arc.rate_theta);
    CHECK(g->arc.robust.sigma1_m2_s3 == c1.arc.robust.sigma1_m2_s3);
    CHECK(g->arc.network.input_bound == c1.arc.network.input_bound);
    CHECK(g->performance.rho0_m == c1.performance.rho0_m);
    CHECK(g->eta2_s == c1.eta2_s);
  }

  CHECK(c2.arc.initial_theta == c1.arc.initial_theta);
  CHECK(c3.arc.initial_theta == ParameterVector(1.5, 2e6, 1.4e-5, 0.2));  // what C3 sets: the paper profile's θ

  // A derived table overrides one key of a nested table, keeping the rest.
  const std::string text = replaced(case1_text(), "label = \"PPARC\"\nnetworks = false\n",
                                    "label = \"PPARC\"\nnetworks = false\n\n[controllers.C2.robust]\ndelta1 = 0.9\n");
  const LoadResult o = load_edited(text);
  INFO("issues:\n", all_issues(o));
  REQUIRE(o.config.has_value());
  CHECK(ppnarc(*o.config, "C2").arc.robust.delta1 == 0.9);
  CHECK(ppnarc(*o.config, "C2").arc.robust.sigma1_m2_s3 == c1.arc.robust.sigma1_m2_s3);
  CHECK(ppnarc(*o.config, "C1").arc.robust.delta1 == c1.arc.robust.delta1);
}

TEST_CASE("config: an override of a nonexistent key is an error") {
  // In a derived controller table: a key the schema does not have.
  CHECK_ISSUE(load_edited(replaced(case1_text(), "label = \"PPARC\"\n", "label = \"PPARC\"\nk9 = 3.0\n")),
              "controllers.C2.k9", "unknown key");
  // A base that does not exist.
  CHECK_ISSUE(load_edited(replaced(case1_text(), "base = \"C1\"\nlabel = \"PPARC\"", "base = \"C9\"\nlabel = \"PPARC\"")),
              "controllers.C2.base", "");
  // Through the override list of load_case_text.
  const LoadResult r = load_edited(case1_text(), {{"plant.nonexistent_gain", "1.0"}});
  check_rejected(r);
  CHECK_ISSUE(r, "plant.nonexistent_gain", "does not have");
  CHECK_ISSUE(load_edited(case1_text(), {{"nosuchtable.mass_kg", "1.0"}}), "nosuchtable.mass_kg", "does not have");
  // An override of an existing key applies, and is validated like the file.
  const LoadResult ok = load_edited(case1_text(), {{"simulation.controller_period_s", "5e-5"}});
  INFO("issues:\n", all_issues(ok));
  REQUIRE(ok.config.has_value());
  CHECK(ok.config->simulation.controller_period_s == 5e-5);
  CHECK_ISSUE(load_edited(case1_text(), {{"plant.mass_kg", "-1.0"}}), "plant.mass_kg", "> 0");
  // The value came from the override, not the file: the message says so; a near miss gets its suggestion.
  CHECK_ISSUE(load_edited(case1_text(), {{"plant.mass_kg", "-1.0"}}), "plant.mass_kg",
              "(the value of the override plant.mass_kg = -1.0, not the file's)");
  CHECK_ISSUE(load_edited(case1_text(), {{"plant.mass_kq", "1.0"}}), "plant.mass_kq",
              "no 'mass_kq' in [plant]; did you mean 'mass_kg'?");
  CHECK_ISSUE(load_edited(case1_text(), {{"plant.mass_kg.x", "1.0"}}), "plant.mass_kg.x", "'plant.mass_kg' is a value");
  CHECK_ISSUE(load_edited(case1_text(), {{"plant.mass_kg", "= ="}}), "plant.mass_kg", "not TOML");
}

TEST_CASE("config: the output options simulation.trace and trace_every may be left out, and then keep every sample") {
  std::string text = case1_text();
  text = replaced(text, "trace = true ", "# trace = true ");
  text = replaced(text, "trace_every = 1 ", "# trace_every = 1 ");
  const LoadResult r = load_case_text(text, "old.toml");
  REQUIRE(r.issues.empty());
  CHECK(r.config->simulation.trace);
  CHECK(r.config->simulation.trace_every == 1);
}

TEST_CASE("config: a plant step outside RK4's stability region is refused, naming the substeps that would do") {
  // Case 1 with a 960 Hz spool at 1 kHz: two substeps (500 µs) cannot hold the spool.
  const ConfigOverrides loop = {{"simulation.controller_period_s", "1e-3"}, {"plant.valve.spool_dynamics", "true"},
                                {"plant.valve.spool_natural_frequency_rad_s", "6031.9"}};
  ConfigOverrides two = loop;
  two.push_back({"simulation.plant_substeps", "2"});
  const LoadResult r = load_edited(case1_text(), two);
  CHECK_ISSUE(r, "simulation.plant_substeps", "outside RK4's stability region for the spool");
  const ConfigIssue* issue = find_issue(r, "simulation.plant_substeps");
  REQUIRE(issue != nullptr);
  const std::string marker = "plant_substeps = ";
  const auto would_do = issue->message.find(" or more would do");
  REQUIRE(would_do != std::string::npos);
  const auto at = issue->message.rfind(marker, would_do);
  REQUIRE(at != std::string::npos);
  const int needed = std::stoi(issue->message.substr(at + marker.size()));
  CHECK(issue->message.find(std::to_string(needed) + " or more would do") != std::string::npos);
  ConfigOverrides enough = loop, one_short = loop;
  enough.push_back({"simulation.plant_substeps", std::to_string(needed)});
  one_short.push_back({"simulation.plant_substeps", std::to_string(needed - 1)});
  const LoadResult ok = load_edited(case1_text(), enough);
  INFO("issues:\n", all_issues(ok));
  CHECK(ok.config.has_value());
  CHECK_ISSUE(load_edited(case1_text(), one_short), "simulation.plant_substeps", "or more would do");
  // The shipped step of Case 1 (100 µs, no spool) is far inside.
  CHECK(load_case_file(kCases + "case1.toml").issues.empty());
}

TEST_CASE("config: a near miss is answered with the closest key, and a base's mistake is reported once") {
  // k1 misspelt in C1, which C2 and C3 copy (base = "C1"): one issue, at C1, with its line and the key meant.
  const std::string text = replaced(case1_text(), "k1 = ", "kl = ");
  const LoadResult r = load_edited(text);
  INFO("issues:\n", all_issues(r));
  CHECK_ISSUE(r, "controllers.C1.kl", "unknown key (line " + std::to_string(line_of(text, "kl = ")) +
                                          "); did you mean 'k1'?");
  for (const ConfigIssue& i : r.issues) CHECK(i.key.rfind("controllers.C1.", 0) == 0);
  // The missing k1 is C1's as well, once; the copies inherit nothing to report.
  CHECK_ISSUE(r, "controllers.C1.k1", "missing key");
  CHECK(r.issues.size() == 2);
  // In a nested table, and no suggestion where nothing is near.
  CHECK_ISSUE(load_edited(replaced(case1_text(), "gain_a = 2.0\n", "gain_a = 2.0\nslope_bb = 1.0\n")),
              "controllers.C1.network.activation.slope_bb", "did you mean 'slope_b'?");
  const LoadResult far = load_edited(replaced(case1_text(), "mass_kg = 100.0\n", "mass_kg = 100.0\nzzzz = 1\n"));
  CHECK_ISSUE(far, "plant.zzzz", "unknown key");
  CHECK(find_issue(far, "plant.zzzz", "did you mean") == nullptr);
  // A copy's own mistake stays its own.
  CHECK_ISSUE(load_edited(replaced(case1_text(), "label = \"PPARC\"\n", "label = \"PPARC\"\nadaptaton = false\n")),
              "controllers.C2.adaptaton", "did you mean 'adaptation'?");
}

TEST_CASE("config: a bound a base breaks is reported once, at the base, with its line, and a copy's own at the copy") {
  // k1 out of its bound in C1 (a value that reads, so validation finds it), which C2 and C3 copy.
  const std::string text = replaced(case1_text(), "k1 = 18.0", "k1 = -18.0");
  const LoadResult r = load_edited(text);
  INFO("issues:\n", all_issues(r));
  REQUIRE(r.issues.size() == 1);
  CHECK(r.issues[0].key == "controllers.C1.k1");
  CHECK(r.issues[0].message == "-18 must be >= 0 (line " + std::to_string(line_of(text, "k1 = -18.0")) + ")");
  // C2 setting its own bad k1 beside C1's: both, each at its own line.
  const std::string own = replaced(text, "base = \"C1\"\nlabel = \"PPARC\"\n",
                                   "base = \"C1\"\nlabel = \"PPARC\"\nk1 = -18.0\n");
  const LoadResult both = load_edited(own);
  INFO("issues:\n", all_issues(both));
  REQUIRE(both.issues.size() == 2);
  CHECK_ISSUE(both, "controllers.C1.k1", "(line " + std::to_string(line_of(own, "k1 = -18.0")) + ")");
  CHECK_ISSUE(both, "controllers.C2.k1", "must be >= 0 (line " + std::to_string(line_of(own, "label = \"PPARC\"\nk1") + 1) + ")");
  // A nested bound outside any controller gets its line too.
  const std::string nested = replaced(case1_text(), "mass_kg = 100.0", "mass_kg = -100.0");
  CHECK_ISSUE(load_edited(nested), "plant.mass_kg",
              "must be > 0 (line " + std::to_string(line_of(nested, "mass_kg = -100.0")) + ")");
}
