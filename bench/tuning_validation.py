"""Which tuning round's gains to ship: each candidate file's gains on validation plants that neither the
tuning (seed 1) nor the robustness table (seed 2) uses, by the tuner's own objective (ehservo.robustness.tuning
.Objective), with median / p95 / worst max |e| and the funnel held beside it.

    .venv/bin/python bench/tuning_validation.py --seed 3 --plants 1000 C1=old.toml C1=new.toml PID=...

The rule the shipped tuned files follow (docs/studies.md): a round's gains replace the file's only if their
objective here is lower. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from ehservo.cluster import dask_client
from ehservo.robustness.plants import DEFAULT_MARGIN, DEFAULT_VARY, PlantSet
from ehservo.robustness.report import statistics
from ehservo.robustness.runner import run_plants
from ehservo.robustness.tuning import Objective


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("candidates", nargs="+", metavar="KEY=FILE", help="a controller and a scenario file")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--plants", type=int, default=1000)
    parser.add_argument("--tail-share", type=float, default=0.025)
    parser.add_argument("--funnel-weight", type=float, default=1e-3, metavar="M")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    objective = Objective("cvar", tail_share=args.tail_share, funnel_weight_m=args.funnel_weight)
    print(f"{args.plants} plants of seed {args.seed}, margin {DEFAULT_MARGIN:g}; objective: the "
          f"{objective.describe()}\n")
    print("| controller | file | objective (m) | median / p95 / worst max \\|e\\| (m) | funnel held |")
    print("|---|---|---:|---|---:|")
    with dask_client(args.workers) as client:
        for candidate in args.candidates:
            key, _, path = candidate.partition("=")
            plants = PlantSet.of_scenario(Path(path), {}, vary=DEFAULT_VARY, margin=DEFAULT_MARGIN, seed=args.seed)
            rows = run_plants(client, plants, args.plants, [key])
            (st,) = statistics(rows, [key])
            held = st.get("funnel_held_share")
            held = "—" if held is None or (isinstance(held, float) and math.isnan(held)) else f"{held:.1%}"
            print(f"| {key} | `{path}` | {objective.of(rows):.4g} | {st['median_max_abs_e']:.3g} / "
                  f"{st['p95_max_abs_e']:.3g} / {st['worst_max_abs_e']:.3g} | {held} |", flush=True)


if __name__ == "__main__":
    main()
