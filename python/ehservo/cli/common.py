"""What several commands share: the usage error, the parser class, checks of the inputs, argument groups and
the staging of outputs.

Every check raises UsageError, which ``ehservo.cli.main`` reports as one line on stderr with exit code 2.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import Optional, Sequence

import ehservo
from ehservo.scenarios import CASES, toml_literal

try:  # Python >= 3.11
    import tomllib as _toml
except ModuleNotFoundError:  # pragma: no cover - older Pythons with tomli installed
    try:
        import tomli as _toml  # type: ignore[no-redef]
    except ModuleNotFoundError:
        _toml = None  # type: ignore[assignment]

PROG = "ehservo"


class UsageError(Exception):
    """Bad command-line input: reported as one line on stderr, exit code 2."""


class Parser(argparse.ArgumentParser):
    """argparse that reports a bad argument as one line instead of usage + error."""

    def error(self, message: str):  # type: ignore[override]
        raise UsageError(f"{message} (see '{self.prog} --help')")


# -- input -------------------------------------------------------------------


def parse_set(items: Sequence[str]) -> dict:
    """`--set key=value` items as {dotted_key: value}, values parsed as TOML values."""
    overrides: dict = {}
    for item in items or ():
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key or not text.strip():
            raise UsageError(f"bad --set '{item}': expected key=value, e.g. --set simulation.duration_s=6.0")
        if not re.fullmatch(r"[A-Za-z0-9_\-]+(\.[A-Za-z0-9_\-]+)*", key):
            raise UsageError(f"bad --set '{item}': '{key}' is not a dotted key like controllers.C1.k1")
        if _toml is None:  # pragma: no cover
            raise UsageError("--set needs Python >= 3.11 (tomllib) or the tomli package")
        try:
            parsed = _toml.loads("v = " + text)
        except _toml.TOMLDecodeError as exc:
            raise UsageError(
                f"bad --set '{item}': '{text}' is not a TOML value ({exc}); strings need quotes: key='\"text\"'"
            ) from None
        if set(parsed) != {"v"}:
            raise UsageError(f"bad --set '{item}': '{text}' is more than one TOML value")
        value = parsed["v"]
        try:
            toml_literal(value)
        except TypeError:
            raise UsageError(
                f"bad --set '{item}': a {type(value).__name__} cannot override a scenario value "
                "(use a number, boolean, string or list)"
            ) from None
        overrides[key] = value
    return overrides


def load(source, overrides: Optional[dict] = None):
    return ehservo.load_case(source, overrides or None)


def check_out_dir(out: str) -> Path:
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise UsageError(f"--out {out}: exists and is not a directory")
    return path


def check_controllers(config, requested: Optional[Sequence[str]]) -> list[str]:
    keys = list(config.controller_keys)
    if not requested:
        return keys
    chosen: list[str] = []
    for key in requested:
        if key not in keys:
            raise UsageError(f"no controller '{key}' in {config.source} (it has {', '.join(keys)})")
        if key not in chosen:
            chosen.append(key)
    return chosen


def read_variant(path: Optional[str]):
    """The --variant file, or None."""
    from ehservo.variants import VariantError, load_variant

    if path is None:
        return None
    try:
        return load_variant(path)
    except VariantError as exc:
        raise UsageError(f"--variant: {exc}") from None


def variant_overrides(variant, scenario: str, known: Optional[Sequence[str]] = None) -> dict:
    """What the variant sets in `scenario`; a variant that sets nothing there, or (for the paper's cases) names
    a scope that is neither [all] nor a case, is refused: a misspelt [Case2] must not pass as applied."""
    from ehservo.variants import ALL

    if variant is None:
        return {}
    unknown = [s for s in variant.scopes if known is not None and s != ALL and s not in known]
    if unknown:
        raise UsageError(f"--variant {variant.source}: [{unknown[0]}] is neither [all] nor a scenario name "
                         f"({', '.join(known)})")
    overrides = variant.overrides_for(scenario)
    if not overrides:
        raise UsageError(f"--variant {variant.source}: names nothing for scenario '{scenario}' (its tables: "
                         f"{', '.join(f'[{s}]' for s in variant.scopes)})")
    return overrides


def trace_overrides(args) -> dict:
    """--trace-every N / --no-trace as overrides of the scenario's [simulation] table."""
    if args.no_trace:
        return {"simulation.trace": False}
    if args.trace_every is not None:
        if args.trace_every < 1:
            raise UsageError(f"--trace-every {args.trace_every}: must be at least 1 (--no-trace keeps no trace)")
        return {"simulation.trace": True, "simulation.trace_every": args.trace_every}
    return {}


def shown(path: Path) -> str:
    """A shipped scenario as firmware_config/…, wherever the package is installed; any other file as given."""
    from ehservo.scenarios import config_root

    try:
        return str(Path("firmware_config") / Path(path).resolve().relative_to(config_root().resolve()))
    except ValueError:
        return str(path)


def scenario_file(text: str) -> Path:
    """SCENARIO: a case number of the paper (1, 2, 3) or a scenario file."""
    path = ehservo.case_path(int(text)) if text in {str(c) for c in CASES} else Path(text)
    if not path.is_file():
        raise UsageError(f"scenario file not found: {text}" if not path.exists() else f"not a file: {text}")
    return path


def cluster_options(workers: Optional[int]) -> int:
    workers = 2 if workers is None else workers
    if workers < 1:
        raise UsageError(f"--workers must be >= 1, got {workers}")
    return workers


MAX_SAMPLES = 10_000_000  # plants of one Monte Carlo set: a million chunks of tasks at most


def plant_set(args, path: Path, overrides: dict):
    """The Monte Carlo set of --vary, --margin, --theta-margin and --seed on the scenario, checked before any run."""
    from ehservo.robustness.plants import DEFAULT_VARY, MonteCarloError, PlantSet, check_plant_set

    if args.seed < 0:
        raise UsageError(f"--seed must be >= 0, got {args.seed}")
    vary = tuple(v.strip() for v in args.vary.split(",") if v.strip()) if args.vary is not None else DEFAULT_VARY
    if args.vary is not None and not vary:
        raise UsageError("--vary: names no quantity")
    plants = PlantSet.of_scenario(path, overrides, vary=vary, margin=args.margin, seed=args.seed,
                                  theta_margin=args.theta_margin)
    try:
        return plants, check_plant_set(plants)
    except MonteCarloError as exc:
        raise UsageError(str(exc)) from None


# -- arguments -----------------------------------------------------------------


def trace_options(parser: argparse.ArgumentParser) -> None:
    trace = parser.add_mutually_exclusive_group()
    trace.add_argument("--trace-every", type=int, metavar="N", help="keep one trace row per N controller samples "
                       "(simulation.trace_every); figures and the CSV say so; the metrics always use every sample")
    trace.add_argument("--no-trace", action="store_true", help="keep no trace (simulation.trace = false): metrics "
                       "only, no CSV and no figure; memory then does not grow with the duration")


def cluster_arguments(parser: argparse.ArgumentParser) -> None:
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, help="LocalCluster worker processes (default 2)")
    where.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask scheduler, e.g. tcp://host:8786")


def plant_set_arguments(parser: argparse.ArgumentParser, seed_help: str) -> None:
    """--seed, --vary, --margin, --theta-margin and --set: the Monte Carlo set of plants (ehservo.robustness.plants)."""
    parser.add_argument("--seed", type=int, default=1, help=seed_help)
    parser.add_argument("--vary", metavar="NAMES", help="comma-separated quantities to draw (default: friction, "
                        "bulk_modulus, leakage, valve_gain, spool, noise, disturbance; also mass, period, delay)")
    parser.add_argument("--margin", type=float, default=0.1, help="widen every interval by this share of its width "
                        "on each side (default 0.1)")
    parser.add_argument("--theta-margin", type=float, metavar="MARGIN", help="widen θ's intervals by this share "
                        "instead, the rest by --margin: a parameter box wrong by that much (default: --margin)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a scenario value first (repeatable)")


# -- output --------------------------------------------------------------------
