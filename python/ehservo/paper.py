"""What the paper printed that ehservo is checked against: the published rows of Tables 3 and 4.

Yu, Yao, Yang, Actuators 2026, 15, 312. The rows of the ablations (no networks) are
given; C1's rows in both cases and Case 2's C2 row are withheld on purpose: ehservo's
figures for them are predictions. Values in m, the minus signs of the exponents restored
(``5.50 × 10 4`` is 5.50e-4).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence


@dataclass(frozen=True)
class PublishedRow:
    """One published row (m): max |e|, the paper's "Average μ" and its "Mean Square σ"."""

    case: int
    key: str
    label: str
    max_abs_e: float
    average: float  # "Average μ": compared, not fitted (its reading is open: mean e fits it best)
    rms_e: float    # "Mean Square σ", read as RMS e: 0.58-0.71 of max |e|, a sinusoid's ratio


PUBLISHED = (
    PublishedRow(1, "C2", "PPARC", 5.50e-4, 6.05e-5, 3.18e-4),  # Table 3
    PublishedRow(1, "C3", "PPRC", 5.58e-4, 4.29e-5, 3.28e-4),
    PublishedRow(2, "C3", "PPARC", 1.06e-4, 1.46e-5, 7.50e-5),  # Table 4
    PublishedRow(2, "C4", "PPRC", 1.08e-4, 1.53e-5, 7.60e-5),
)


def published_rows(case: int) -> tuple[PublishedRow, ...]:
    return tuple(r for r in PUBLISHED if r.case == case)


def _ratio(ours, paper: float):
    return None if ours is None else ours / paper


def comparison(rows: Sequence[PublishedRow], metrics: Sequence[Mapping]) -> list[dict]:
    """Each published row beside our metrics of it (SimulationResult.metrics): max |e| and RMS e with their ratios,
    the paper's Average μ beside our mean e and mean |e|."""
    return [{"case": row.case, "key": row.key, "label": row.label,
             "paper_max_abs_e": row.max_abs_e, "max_abs_e": m["max_abs_e"],
             "max_ratio": _ratio(m["max_abs_e"], row.max_abs_e),
             "paper_rms_e": row.rms_e, "rms_e": m["rms_e"], "rms_ratio": _ratio(m["rms_e"], row.rms_e),
             "paper_average": row.average, "mean_e": m["mean_e"], "mean_abs_e": m["mean_abs_e"],
             "diverged": m["diverged"]}
            for row, m in zip(rows, metrics)]
