"""Analysis of tracking runs: error metrics, timeseries files, the paper's figures, run reports.

Importing this package does not import matplotlib; :mod:`lftrack.agents.analysis.plots` imports it lazily
when a figure is drawn, always on the Agg canvas.
"""

from ._common import TimeseriesError
from .metrics import (
    TAIL_WINDOW_S,
    compute_metrics,
    deviation_from_ideal,
    error_signals,
    settling_time,
    tail_mask,
    tail_per_follower,
    write_metrics,
)
from .plots import plot_first_order, plot_run, plot_second_order
from .report import summary_table, write_report
from .timeseries_io import load_csv, load_npz, save_csv, save_npz

__all__ = [
    "TAIL_WINDOW_S",
    "TimeseriesError",
    "compute_metrics",
    "deviation_from_ideal",
    "error_signals",
    "load_csv",
    "load_npz",
    "plot_first_order",
    "plot_run",
    "plot_second_order",
    "save_csv",
    "save_npz",
    "settling_time",
    "summary_table",
    "tail_mask",
    "tail_per_follower",
    "write_metrics",
    "write_report",
]
