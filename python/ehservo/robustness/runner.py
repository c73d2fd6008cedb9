"""Running a Monte Carlo set: chunks of samples as Dask tasks, each chunk one call of the C++ batch runner
(``_core.run_batch``: a thread pool with the GIL released, metrics only), results streaming back as the
chunks finish. A run is *clean* when it does not diverge and |u| stays within the valve's ±saturation_v over
the whole run (``margin.unclean_reason``).
"""

from __future__ import annotations

from typing import Optional, Sequence, TextIO

from ehservo import _core, theta
from ehservo.margin import unclean_reason
from ehservo.progress import Progress
from ehservo.robustness.plants import PlantSet, plant_table

CHUNK_SAMPLES = 16

RESULT_COLUMNS = ("max_abs_e", "rms_e", "window_start_s", "window_end_s", "run_max_abs_e", "run_max_abs_u",
                  "saturated_share", "funnel_share", "diverged", "clean")


def run_chunk(plants: PlantSet, samples: Sequence[int], controllers: Sequence[str], threads: int = 1) -> list[dict]:
    """One Dask task: the samples' plants, every controller on each, in C++. One row per (sample, controller):
    the sample, the controller, the drawn values, the plant's θ (theta.theta1 … theta.theta4: what the
    controllers' box bounds), then RESULT_COLUMNS: max |e| and RMS e over the metrics
    window and the window itself; max |e|, max |u| and the saturated share over the whole run, the funnel
    share, diverged, clean."""
    base = plants.base()
    d = base.to_dict()
    limit = float(d["plant"]["valve"]["saturation_v"])
    drawn, configs = zip(*(plants.sample(i, base, d) for i in samples)) if samples else ((), ())
    results = _core.run_batch(list(configs), list(controllers), threads)
    rows = []
    for i, values, per_controller in zip(samples, drawn, results):
        plant = plant_table(d, values)
        th = {f"theta.theta{j + 1}": float(t) for j, t in enumerate(theta.of_plant(plant))}
        for key in controllers:
            m = per_controller[key]
            rows.append({"sample": int(i), "controller": key, "label": base.label(key), **values, **th,
                         **{k: m[k] for k in RESULT_COLUMNS[:7]}, "funnel_share": m["funnel_violation_share"],
                         "diverged": m["diverged"], "clean": not unclean_reason(m, limit)})
    return rows


def chunks(n: int, size: int = CHUNK_SAMPLES) -> list[list[int]]:
    return [list(range(start, min(n, start + size))) for start in range(0, n, size)]


def run_plants(client, plants: PlantSet, n: int, controllers: Sequence[str], *, threads: int = 1,
               progress: Optional[TextIO] = None, label: str = "") -> list[dict]:
    """Every controller on samples 0 … n−1, chunk by chunk as Dask tasks; rows sorted by (sample, controller
    order), so the table does not depend on the workers or on which chunk finished first. Progress (named
    `label`) on `progress`: ehservo.progress."""
    from distributed import as_completed

    parts = chunks(n)
    futures = client.map(run_chunk, [plants] * len(parts), parts, [list(controllers)] * len(parts),
                         [threads] * len(parts), pure=False)
    rows: list[dict] = []
    with Progress(n * len(controllers), progress, "runs", label) as bar:
        for future in as_completed(futures):
            chunk_rows = future.result()
            rows.extend(chunk_rows)
            bar.advance(len(chunk_rows))
    order = {key: j for j, key in enumerate(controllers)}
    rows.sort(key=lambda r: (r["sample"], order[r["controller"]]))
    return rows
