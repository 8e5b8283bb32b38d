"""Shielded-versus-unshielded training of SB3 agents over seeds: the ``safeshield`` command's library.

* :func:`compare` with a :class:`CompareConfig` runs a sweep (local processes or Ray) and writes, per run,
  ``runs/<env>__<algo>__<shield>__seed<k>/`` (``episodes.csv``, ``eval.csv``, ``model.zip``, TensorBoard
  logs, ``run.json``), then ``summary.csv`` and ``plots/*.png``.
* :func:`load_runs`, :func:`summarize`, :func:`plot_directory` rebuild the summary and plots from disk.

Needs the ``compare`` extra: ``pip install 'safe-cbf-shields[compare]'``.
"""

from safeshield.plots import plot_directory
from safeshield.run import RunSpec, execute_run
from safeshield.summary import format_table, load_runs, summarize
from safeshield.sweep import CompareConfig, ConfigError, SweepResult, compare, plan_runs

__all__ = [
    "CompareConfig",
    "ConfigError",
    "RunSpec",
    "SweepResult",
    "compare",
    "execute_run",
    "format_table",
    "load_runs",
    "plan_runs",
    "plot_directory",
    "summarize",
]
