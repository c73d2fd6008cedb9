"""``ehservo tune``: one controller's gains by Optuna over a fixed Monte Carlo set of plants, trials on Dask."""

from __future__ import annotations

import time
from pathlib import Path
from typing import TextIO

import ehservo
from ehservo.cli.common import (MAX_SAMPLES, UsageError, check_controllers, check_out_dir, cluster_arguments,
                                cluster_options, load, parse_set, plant_set, plant_set_arguments, scenario_file, shown)
from ehservo.staging import staged
from ehservo.scenarios import toml_literal

# --validation-seed's default, from --seed: not + 1, which for the default --seed 1 is the robustness table's
# seed 2 (ehservo study): gains chosen on the plants they are then judged on would be judged on their own choice.
VALIDATION_SEED_OFFSET = 2


def tuning_statistics() -> tuple:
    from ehservo.robustness.tuning import STATISTICS
    return STATISTICS


def add_parser(subparsers) -> None:
    tu = subparsers.add_parser("tune", help="a controller's gains by Optuna over a fixed Monte Carlo set of plants",
                               description="Searches one controller's gains (TPE, seeded; ranges in "
                               "ehservo.robustness.tuning) for the least 95th-percentile (or worst, or CVaR) max |e| "
                               "over a fixed set of plants at the period and delay given, trials on Dask; writes DIR/tuned.toml (the "
                               "scenario with the tuned gains; with --validate, the file's own unless the tuned do better on "
                               "plants of another seed too), DIR/trials.csv, DIR/history.png, DIR/importance.png, "
                               "DIR/summary.md.")
    tu.add_argument("scenario", metavar="SCENARIO", help="a case number (1, 2, 3) or a scenario file")
    tu.add_argument("--controller", required=True, metavar="KEY", help="the controller to tune, e.g. C1 or PID")
    tu.add_argument("--period", type=float, required=True, metavar="S", help="controller period, e.g. 1e-3")
    tu.add_argument("--delay", type=int, default=0, metavar="PERIODS", help="input delay in periods (default 0)")
    tu.add_argument("--trials", type=int, required=True, metavar="N", help="trials (a resumed study counts its own)")
    tu.add_argument("--plants", type=int, default=64, metavar="N", help="plants of the fixed set (default 64)")
    plant_set_arguments(tu, "seed of the sampler and of the plants (default 1)")
    tu.add_argument("--max-saturated", type=float, default=0.01, metavar="SHARE",
                    help="share of samples |u| may spend at the valve's rated input before a run is penalised "
                    "(default 0.01)")
    tu.add_argument("--objective", choices=tuning_statistics(), default="p95",
                    help="the statistic of max |e| over the plants: p95 (default), worst (the worst plant), cvar "
                    "(the mean of the worst --tail-share)")
    tu.add_argument("--tail-share", type=float, default=0.1, metavar="SHARE",
                    help="cvar: the share of worst plants it averages (default 0.1)")
    tu.add_argument("--funnel-weight", type=float, default=0.0, metavar="M",
                    help="metres added to a run's max |e| per unit share of its samples outside the funnel "
                    "(default 0: not counted)")
    tu.add_argument("--transformation", action="append", choices=("linear", "barrier"), default=[],
                    help="PPNARC's error transformation: once to fix it, twice (linear and barrier) to search it "
                    "(default: the scenario's)")
    tu.add_argument("--validate", type=int, default=0, metavar="N",
                    help="then run the file's own gains and the tuned ones on N plants of --validation-seed and "
                    "write the tuned gains only if they do better there too (default 0: no validation)")
    tu.add_argument("--validation-seed", type=int, metavar="SEED",
                    help="seed of the validation plants, not --seed (default: --seed + 2)")
    tu.add_argument("--storage", metavar="URL", help="Optuna storage to resume from, e.g. sqlite:///study.db")
    tu.add_argument("--study-name", metavar="NAME", help="the study's name in the storage (default: scenario-KEY)")
    cluster_arguments(tu)
    tu.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    tu.set_defaults(func=run)


def run(args, out: TextIO) -> int:
    from ehservo.cluster import ClusterError, dask_client
    from ehservo.robustness import tuning
    from ehservo.scenarios import loop_overrides, toml_document

    for flag, value in (("--trials", args.trials), ("--plants", args.plants)):
        if value < 1:
            raise UsageError(f"{flag} must be >= 1, got {value}")
    for flag, value in (("--plants", args.plants), ("--validate", args.validate)):
        if value > MAX_SAMPLES:
            raise UsageError(f"{flag} must be at most {MAX_SAMPLES:,} plants, got {value}")
    if not args.period > 0:
        raise UsageError(f"--period must be > 0 s, got {args.period}")
    if args.delay < 0:
        raise UsageError(f"--delay must be >= 0 periods, got {args.delay}")
    if args.validate < 0:
        raise UsageError(f"--validate must be >= 0 plants, got {args.validate}")
    if args.validation_seed is not None and not args.validate:
        raise UsageError(f"--validation-seed {args.validation_seed}: validates nothing without --validate N")
    if args.validation_seed is not None and args.validation_seed < 0:
        raise UsageError(f"--validation-seed must be >= 0, got {args.validation_seed}")
    validation_seed = args.seed + VALIDATION_SEED_OFFSET if args.validation_seed is None else args.validation_seed
    if args.validate and validation_seed == args.seed:
        raise UsageError(f"--validation-seed {validation_seed}: the tuning's own --seed, so its plants would be the "
                         f"tuning's; give another, e.g. --validation-seed {args.seed + VALIDATION_SEED_OFFSET}")
    if not 0 <= args.max_saturated <= 1:
        raise UsageError(f"--max-saturated must lie in [0, 1], got {args.max_saturated}")
    if args.storage is not None:
        if not args.storage.startswith("sqlite:///"):
            raise UsageError(f"--storage {args.storage}: expected sqlite:///FILE.db")
        folder = Path(args.storage[len("sqlite:///"):]).parent
        if not folder.is_dir():
            raise UsageError(f"--storage {args.storage}: folder {folder} does not exist")
    try:
        objective = tuning.Objective(args.objective, args.tail_share, args.funnel_weight, args.max_saturated)
    except tuning.TuningError as exc:
        flag = ("--tail-share" if "tail share" in str(exc) else "--funnel-weight" if "funnel" in str(exc)
                else "--objective")
        raise UsageError(f"{flag}: {exc}") from None
    workers = cluster_options(args.workers)
    path = scenario_file(args.scenario)
    out_dir = check_out_dir(args.out)
    file_overrides = parse_set(args.set)
    try:
        base = load(path, file_overrides)
        loop = loop_overrides(base, args.period, args.delay)
        load(path, {**file_overrides, **loop})
    except ehservo.ConfigError as exc:
        raise UsageError(f"--period {args.period:g} --delay {args.delay}: {exc}") from None
    plants, base = plant_set(args, path, {**file_overrides, **loop})
    key = check_controllers(base, [args.controller])[0]
    spec = base.to_dict()["controllers"][key]
    try:
        tuning.search_space(spec, args.period)
    except tuning.TuningError as exc:
        raise UsageError(f"--controller {key}: {exc}") from None
    if args.transformation and spec["type"] != "ppnarc":
        raise UsageError(f"--transformation: controller {key} ({spec['type']}) has no error transformation")
    where = args.scheduler or f"a LocalCluster of {workers} workers"
    out.write(f"tuning {key} ({base.label(key)}) of {path} at {args.period:g} s with {args.delay} period(s) of "
              f"delay: {args.trials} trials of {args.plants} plants (seed {plants.seed}), objective the "
              f"{objective.describe()}, on {where}\n")
    out.flush()
    started = time.perf_counter()
    try:
        with dask_client(workers, args.scheduler) as client:
            result = tuning.tune(client, plants, args.plants, key, args.trials, args.seed, objective=objective,
                                 transformations=args.transformation, storage=args.storage,
                                 study_name=args.study_name, progress=out)
            validation = None
            if args.validate:
                out.write(f"validating {key}: the file's gains and the tuned on {args.validate} plants of seed "
                          f"{validation_seed}\n")
                out.flush()
                validation = tuning.validate(client, plants, args.validate, validation_seed, result, progress=out)
    except (ClusterError, tuning.TuningError) as exc:
        raise UsageError(str(exc)) from None
    tuned = ehservo.load_case_text(plants.text, plants.name,
                                   {**dict(plants.overrides), **tuning.gains_to_write(result, validation)})
    header = (f"{base.name} with {key}'s gains tuned by `ehservo tune` (ehservo {ehservo.__version__}): "
              f"{args.trials} trials, {args.plants} plants of seed {plants.seed}, {plants.margins()}, "
              f"drawn {', '.join(plants.vary)}; period {args.period:g} s, delay {args.delay}. Objective (the "
              f"{objective.describe()}) {result.start_value:.4g} with the file's gains, {result.best_value:.4g} "
              f"tuned" + (f"; {validation.describe()}" if validation is not None else "") + ".\n"
              f"Source: {shown(path)}"
              + ("".join(f"\nOverride: {k} = {toml_literal(v)}" for k, v in file_overrides.items())))
    with staged(out_dir) as (staging, written):
        (staging / "tuned.toml").write_text(toml_document(tuned.to_dict(), header), encoding="utf-8")
        tuning.write_trials_csv(staging / "trials.csv", result)
        tuning.write_plots(staging, result)
        setup = [f"scenario `{shown(path)}`, controller {key} ({base.label(key)}), period {args.period:g} s, delay "
                 f"{args.delay}", f"{args.plants} plants, seed {plants.seed}, drawn: {', '.join(plants.vary)}, "
                 f"{plants.margins()}", f"objective: the {objective.describe()}, max |e| over each run's metrics "
                 f"window, the last {tuned.to_dict()['metrics']['window_s']:g} s of its "
                 f"{tuned.to_dict()['simulation']['duration_s']:g} s"
                 + (f"; error transformation {' or '.join(args.transformation)}" if args.transformation else ""),
                 f"{len(result.trials)} trials (TPE, seed {args.seed}) in "
                 f"{time.perf_counter() - started:.0f} s on {where}",
                 "`tuned.toml`: the scenario with the tuned gains; `trials.csv`: every trial"]
        (staging / "summary.md").write_text(tuning.summary_markdown(f"Tuning {key} of {base.name}", setup, result,
                                                                    validation), encoding="utf-8")
    if validation is not None:
        out.write(validation.describe() + "\n")
    elif result.best_value >= result.start_value:
        out.write("no trial beat the scenario's own gains: keep the file's\n")
    out.write(f"objective {result.start_value:.4g} with the file's gains, {result.best_value:.4g} tuned; wrote "
              f"{', '.join(p.name for p in written)} to {out_dir}\n")
    return 0
