// Reading configuration files: TOML into the plain structs of every
// subsystem, with every problem reported at once. The only place (with the
// loaders beside it) where toml++ is included.
//
// Setup only, never on a real-time path: this header allocates, parses and
// builds strings. It never throws to the caller and never exits; every
// problem is returned as a ConfigIssue naming file, key (with its line),
// value and bound, and all of them are collected before anything is run.
//
// The schema is each struct's visit() (one field list, see
// plant/cylinder_params.hpp): TomlReader walks it, so a key is known to the
// loader exactly when it is a field. Every key is required, an unknown key is
// an error, NaN and infinity are rejected, and integers are accepted where a
// real is expected.
#pragma once

#include <toml++/toml.h>

#include <cmath>
#include <cstdint>
#include <fstream>
#include <optional>
#include <algorithm>
#include <set>
#include <sstream>
#include <string>
#include <utility>
#include <vector>

#include "ehservo/config/enum_names.hpp"
#include "ehservo/types.hpp"

namespace ehservo {

// The schema versions this build reads. Rig files are at 3: version 2 added
// can_interface; 3 each device's communication_error_behaviour (0x1029.1),
// the valve's consumer_timeout_reaction and supervision.safe_state_periods,
// and dropped bus.shutdown_timeout_s (the node escalates instead).
inline constexpr std::int64_t kScenarioSchemaVersion = 1;
inline constexpr std::int64_t kRigSchemaVersion = 3;

struct ConfigIssue {
  std::string file;
  std::string key;  // dotted path, e.g. plant.mass_kg
  std::string message;

  std::string str() const { return file + ": " + key + ": " + message; }
};

// A dotted key and a TOML value as text: {"simulation.controller_period_s", "5e-5"}.
using ConfigOverrides = std::vector<std::pair<std::string, std::string>>;

namespace detail {

template <class T>
struct IsEigenVector : std::false_type {};
template <int N>
struct IsEigenVector<Eigen::Matrix<Scalar, N, 1>> : std::true_type {};

inline std::string format_real(double x) {
  std::ostringstream os;
  os.precision(10);
  os << x;
  return os.str();
}

// The edit distance (insertions, deletions, substitutions) between two keys.
inline std::size_t edit_distance(const std::string& a, const std::string& b) {
  std::vector<std::size_t> row(b.size() + 1);
  for (std::size_t j = 0; j <= b.size(); ++j) row[j] = j;
  for (std::size_t i = 1; i <= a.size(); ++i) {
    std::size_t diagonal = row[0];
    row[0] = i;
    for (std::size_t j = 1; j <= b.size(); ++j) {
      const std::size_t up = row[j];
      row[j] = std::min({row[j] + 1, row[j - 1] + 1, diagonal + (a[i - 1] == b[j - 1] ? 0 : 1)});
      diagonal = up;
    }
  }
  return row[b.size()];
}

// "; did you mean 'k1'?" for the known key nearest to an unknown one, if one is near (a third of its
// letters, at least one), else "".
template <class Keys>
std::string did_you_mean(const std::string& key, const Keys& known) {
  std::string best;
  std::size_t best_distance = std::max<std::size_t>(1, key.size() / 3) + 1;
  for (const auto& k : known) {
    const std::size_t d = edit_distance(key, k);
    if (d < best_distance) best_distance = d, best = k;
  }
  return best.empty() ? "" : "; did you mean '" + best + "'?";
}

inline std::string where(const toml::node& n) {
  const auto& b = n.source().begin;
  return b.line ? " (line " + std::to_string(b.line) + ")" : "";
}

}  // namespace detail

// ---- the reader: a visitor that fills a struct from a TOML table ----------

class TomlReader {
 public:
  // `origins`: where the table's nodes came from when it is a copy (a controller merged with its base): a
  // copied toml++ node has no source region, so a key's line is looked up there, own table first.
  TomlReader(const toml::table& table, std::string prefix, const std::string& file,
             std::vector<ConfigIssue>& issues, std::vector<const toml::table*> origins = {})
      : table_(table), prefix_(std::move(prefix)), file_(file), issues_(issues), origins_(std::move(origins)) {}

  // Reports every key of the table that no field consumed.
  void finish(std::initializer_list<const char*> also_known = {}) {
    std::set<std::string> known_keys = seen_;
    for (const char* a : also_known) known_keys.insert(a);
    for (const auto& [k, node] : table_) {
      const std::string key(k.str());
      if (!known_keys.count(key)) error(key, "unknown key" + at(key, node) + detail::did_you_mean(key, known_keys));
    }
  }

  template <class T>
  void operator()(const char* key, T& value) {
    seen_.insert(key);
    const toml::node* node = table_.get(key);
    if (!node) {
      error(key, "missing key");
      return;
    }
    read(key, *node, value);
  }

  // A key that may be left out: the field keeps its default. Only for
  // output options, never for a value that changes what is simulated.
  template <class T>
  void optional(const char* key, T& value) {
    seen_.insert(key);
    if (const toml::node* node = table_.get(key)) read(key, *node, value);
  }

  template <class S>
  void section(const char* key, S& value) {
    seen_.insert(key);
    const toml::node* node = table_.get(key);
    if (!node || !node->is_table()) {
      error(key, node ? "expected a table" + at(key, *node) : "missing table [" + path(key) + "]");
      return;
    }
    std::vector<const toml::table*> origins;
    for (const toml::table* o : origins_)
      if (const toml::node* n = o->get(key); n && n->is_table()) origins.push_back(n->as_table());
    TomlReader sub(*node->as_table(), path(key), file_, issues_, std::move(origins));
    value.visit(sub);
    sub.finish();
  }

  void error(const std::string& key, const std::string& message) { issues_.push_back({file_, path(key), message}); }
  std::string path(const std::string& key) const { return prefix_.empty() ? key : prefix_ + "." + key; }

 private:
  void read(const char* key, const toml::node& n, Scalar& out) {
    if (!n.is_number()) return error(key, "expected a number, got " + type_name(n) + at(key, n));
    const double x = n.is_integer() ? static_cast<double>(n.as_integer()->get()) : n.as_floating_point()->get();
    if (!std::isfinite(x)) return error(key, "must be finite, got " + detail::format_real(x) + at(key, n));
    out = x;
  }
  void read(const char* key, const toml::node& n, int& out) {
    if (!n.is_integer()) return error(key, "expected an integer, got " + type_name(n) + at(key, n));
    const std::int64_t v = n.as_integer()->get();
    if (v < -2147483647 || v > 2147483647) return error(key, std::to_string(v) + " does not fit an int" + at(key, n));
    out = static_cast<int>(v);
  }
  void read(const char* key, const toml::node& n, std::uint64_t& out) {
    if (!n.is_integer() || n.as_integer()->get() < 0)
      return error(key, "expected a non-negative integer" + at(key, n));
    out = static_cast<std::uint64_t>(n.as_integer()->get());
  }
  void read(const char* key, const toml::node& n, bool& out) {
    if (!n.is_boolean()) return error(key, "expected true or false, got " + type_name(n) + at(key, n));
    out = n.as_boolean()->get();
  }
  void read(const char* key, const toml::node& n, std::string& out) {
    if (!n.is_string()) return error(key, "expected a string, got " + type_name(n) + at(key, n));
    out = n.as_string()->get();
  }
  template <class E, std::enable_if_t<std::is_enum_v<E>, int> = 0>
  void read(const char* key, const toml::node& n, E& out) {
    std::string s;
    if (!n.is_string()) return error(key, "expected one of " + detail::enum_choices<E>() + at(key, n));
    s = n.as_string()->get();
    for (const auto& [name, value] : detail::EnumNames<E>::values)
      if (s == name) {
        out = value;
        return;
      }
    error(key, "\"" + s + "\" is not one of " + detail::enum_choices<E>() + at(key, n));
  }
  template <class Vec, std::enable_if_t<detail::IsEigenVector<Vec>::value, int> = 0>
  void read(const char* key, const toml::node& n, Vec& out) {
    const toml::array* a = n.as_array();
    if (!a || a->size() != static_cast<std::size_t>(Vec::RowsAtCompileTime))
      return error(key, "expected an array of " + std::to_string(Vec::RowsAtCompileTime) + " numbers" +
                            at(key, n));
    for (int i = 0; i < Vec::RowsAtCompileTime; ++i) {
      const toml::node& e = *a->get(static_cast<std::size_t>(i));
      if (!e.is_number()) return error(key, "element " + std::to_string(i) + " is not a number" + at(key, n));
      const double x = e.is_integer() ? static_cast<double>(e.as_integer()->get()) : e.as_floating_point()->get();
      if (!std::isfinite(x))
        return error(key, "element " + std::to_string(i) + " must be finite, got " + detail::format_real(x) +
                              at(key, n));
      out[i] = x;
    }
  }
  // " (line N)" of the key's node, from the node or, for a copy, from where it came from.
  std::string at(const std::string& key, const toml::node& n) const {
    if (n.source().begin.line) return detail::where(n);
    for (const toml::table* o : origins_)
      if (const toml::node* from = o->get(key); from && from->source().begin.line) return detail::where(*from);
    return "";
  }
  static std::string type_name(const toml::node& n) {
    switch (n.type()) {
      case toml::node_type::string: return "a string";
      case toml::node_type::integer: return "an integer";
      case toml::node_type::floating_point: return "a float";
      case toml::node_type::boolean: return "a boolean";
      case toml::node_type::array: return "an array";
      case toml::node_type::table: return "a table";
      default: return "a date/time";
    }
  }

  const toml::table& table_;
  std::string prefix_;
  const std::string& file_;
  std::vector<ConfigIssue>& issues_;
  std::vector<const toml::table*> origins_;
  std::set<std::string> seen_;
};

// ---- validation: bounds, after every key has been read ---------------------

class Validator {
 public:
  Validator(const std::string& file, std::vector<ConfigIssue>& issues) : file_(file), issues_(issues) {}

  void positive(const std::string& key, Scalar x) {
    if (!(x > 0)) fail(key, detail::format_real(x) + " must be > 0");
  }
  void non_negative(const std::string& key, Scalar x) {
    if (!(x >= 0)) fail(key, detail::format_real(x) + " must be >= 0");
  }
  void less(const std::string& key, Scalar x, const std::string& bound_name, Scalar bound) {
    if (!(x < bound))
      fail(key, detail::format_real(x) + " must be < " + bound_name + " = " + detail::format_real(bound));
  }
  void greater(const std::string& key, Scalar x, const std::string& bound_name, Scalar bound) {
    if (!(x > bound))
      fail(key, detail::format_real(x) + " must be > " + bound_name + " = " + detail::format_real(bound));
  }
  void at_least(const std::string& key, Scalar x, const std::string& bound_name, Scalar bound) {
    if (!(x >= bound))
      fail(key, detail::format_real(x) + " must be >= " + bound_name + " = " + detail::format_real(bound));
  }
  void within(const std::string& key, Scalar x, const std::string& lo_name, Scalar lo, const std::string& hi_name,
              Scalar hi) {
    if (!(x >= lo && x <= hi))
      fail(key, detail::format_real(x) + " must lie in [" + lo_name + ", " + hi_name + "] = [" +
                    detail::format_real(lo) + ", " + detail::format_real(hi) + "]");
  }
  template <int N>
  void positive(const std::string& key, const Eigen::Matrix<Scalar, N, 1>& v) {
    for (int i = 0; i < N; ++i) positive(key + "[" + std::to_string(i) + "]", v[i]);
  }
  template <int N>
  void non_negative(const std::string& key, const Eigen::Matrix<Scalar, N, 1>& v) {
    for (int i = 0; i < N; ++i) non_negative(key + "[" + std::to_string(i) + "]", v[i]);
  }
  void fail(const std::string& key, const std::string& message) { issues_.push_back({file_, key, message}); }

 private:
  const std::string& file_;
  std::vector<ConfigIssue>& issues_;
};

// ---- files, overrides, the schema version ----------------------------------

namespace detail {

// Sets `dotted.key = value` in the table, creating nothing: an override of a
// key that does not exist is an error like any unknown key. Empty on
// success, else what is wrong, with the nearest key where one is near.
inline std::string apply_override(toml::table& root, const std::string& dotted, const toml::node& value) {
  toml::table* t = &root;
  std::size_t start = 0;
  for (;;) {
    const std::size_t dot = dotted.find('.', start);
    const std::string part = dotted.substr(start, dot == std::string::npos ? std::string::npos : dot - start);
    const std::string where = start ? "[" + dotted.substr(0, start - 1) + "]" : "the file's top level";
    toml::node* n = t->get(part);
    if (!n) {
      std::vector<std::string> keys;
      for (const auto& [k, v] : *t) keys.emplace_back(k.str());
      return "override of a key the file does not have: no '" + part + "' in " + where + did_you_mean(part, keys);
    }
    if (dot == std::string::npos) {
      t->insert_or_assign(part, value);
      return {};
    }
    if (!n->is_table()) return "override of a key the file does not have: '" + dotted.substr(0, dot) + "' is a value, not a table";
    t = n->as_table();
    start = dot + 1;
  }
}

}  // namespace detail

// The text of the file at `path`, or an issue saying it cannot be opened.
inline std::optional<std::string> read_config_text(const std::string& path, std::vector<ConfigIssue>& issues) {
  std::ifstream in(path, std::ios::binary);
  if (!in) {
    issues.push_back({path, "(file)", "cannot be opened"});
    return std::nullopt;
  }
  std::ostringstream text;
  text << in.rdbuf();
  return text.str();
}

// TOML text parsed into a table, or an issue at the line and column of the
// syntax error.
inline std::optional<toml::table> parse_config_text(const std::string& text, const std::string& file,
                                                    std::vector<ConfigIssue>& issues) {
  try {
    return toml::parse(text, file);
  } catch (const toml::parse_error& e) {
    const auto& b = e.source().begin;
    issues.push_back({file, "line " + std::to_string(b.line) + ", column " + std::to_string(b.column),
                      "TOML syntax error: " + std::string(e.description())});
    return std::nullopt;
  }
}

// Replaces values of the table by `overrides` before it is read (each is
// then validated like the file itself); an override of a key the file does
// not have is an issue.
inline void apply_overrides(toml::table& root, const ConfigOverrides& overrides, const std::string& file,
                            std::vector<ConfigIssue>& issues) {
  for (const auto& [key, value] : overrides) {
    toml::table holder;
    try {
      holder = toml::parse("value = " + value);
    } catch (const toml::parse_error& e) {
      issues.push_back({file, key, "override value '" + value + "' is not TOML: " + std::string(e.description())});
      continue;
    }
    if (std::string wrong = detail::apply_override(root, key, *holder.get("value")); !wrong.empty())
      issues.push_back({file, key, wrong});
  }
}

// Says so where an issue (from index `from` on) is about a value an override gave, not the file: the key
// of an override, or a key inside the table an override replaced.
inline void mark_overridden(std::vector<ConfigIssue>& issues, const ConfigOverrides& overrides, std::size_t from = 0) {
  for (std::size_t i = from; i < issues.size(); ++i) {
    for (const auto& [key, value] : overrides) {
      const std::string& k = issues[i].key;
      if (k == key || (k.size() > key.size() && k.compare(0, key.size(), key) == 0 && k[key.size()] == '.')) {
        issues[i].message += " (the value of the override " + key + " = " + value + ", not the file's)";
        break;
      }
    }
  }
}

// The file's schema_version must be the one this build reads.
inline void check_schema_version(const toml::table& root, TomlReader& r, std::int64_t supported) {
  if (const toml::node* v = root.get("schema_version"); !v || !v->is_integer())
    r.error("schema_version", v ? "expected an integer" : "missing key");
  else if (v->as_integer()->get() != supported)
    r.error("schema_version", std::to_string(v->as_integer()->get()) + " is not supported; this build reads " +
                                  std::to_string(supported));
}

}  // namespace ehservo
