"""The batched engine: many virtual runs of a scenario at once, on ``(batch, N, dim)`` arrays.

See :mod:`lftrack.agents.batch.engine` (what is batched, what falls back to the agent runner) and
:mod:`lftrack.agents.batch.runner` (chunks, analysis, run directories).
"""

from lftrack.agents.batch.engine import BatchRuns, simulate_batch, unbatchable
from lftrack.agents.batch.runner import analyse_runs, run_batch_to_dir

__all__ = ["BatchRuns", "analyse_runs", "run_batch_to_dir", "simulate_batch", "unbatchable"]
