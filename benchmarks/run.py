"""Benchmarks of the shields: per-step overhead, the QP against a numpy floor and cvxpy, SB3 throughput,
multi-robot scaling, the chapter 2 learner, the batched shield, the certificate, the ecosystem adapters
(PettingZoo, the executed-action training mode), the nonlinear shield, and the native vector env.

Run ``python benchmarks/run.py`` (``--quick`` for a short run, ``--out FILE`` for the CSV, default
``benchmarks/results.csv``). Every figure is a *ratio taken in the same run* against a reference measured
alongside it (these machines are noisy; absolute times do not carry): each repeat times the reference and
the subject back to back, the ratio is taken per repeat, and the table gives the median ratio and its
spread (the interquartile range over repeats). Absolute medians are printed too, for orientation only.
``cvxpy`` rows need ``pip install cvxpy`` (the ``bench`` extra) and are skipped without it.
"""

from __future__ import annotations

import argparse
import csv
import io
import os
import platform
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

# each module registers its sections (benchmarks.harness.section)
import benchmarks.bench_batched  # noqa: E402,F401
import benchmarks.bench_certify  # noqa: E402,F401
import benchmarks.bench_counts  # noqa: E402,F401
import benchmarks.bench_ecosystem  # noqa: E402,F401
import benchmarks.bench_learner  # noqa: E402,F401
import benchmarks.bench_peers  # noqa: E402,F401
import benchmarks.bench_qp  # noqa: E402,F401
import benchmarks.bench_scaling  # noqa: E402,F401
import benchmarks.bench_step  # noqa: E402,F401
import benchmarks.bench_vector  # noqa: E402,F401
from benchmarks.bench_sb3 import SB3_OTHER_ENVS  # noqa: E402
from benchmarks.harness import SECTIONS, Settings, render  # noqa: E402
from safeshield.storage import atomic_write_bytes  # noqa: E402


def main(argv=None) -> list:
    sections = sorted(SECTIONS.values(), key=lambda s: s.number)
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="sections:\n" + "\n".join(
                                         f"  {s.name:<10} {s.help}" + ("" if s.default else " [only by name]")
                                         for s in sections))
    parser.add_argument("--quick", action="store_true", help="fewer repeats and sizes (about a minute)")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results.csv")
    parser.add_argument("--only", default="",
                        help="comma-separated sections to run (default: every section not marked [only by name])")
    parser.add_argument("--sb3-runs", type=int, default=None,
                        help="training runs per SB3 row (default 3, 2 with --quick): more narrow the IQR")
    parser.add_argument("--sb3-envs", type=lambda text: tuple(filter(None, text.split(","))), default=(),
                        help=f"comma-separated env ids for sb3-envs (default: {','.join(SB3_OTHER_ENVS)})")
    args = parser.parse_args(argv)
    unknown = sorted(set(args.sb3_envs) - set(SB3_OTHER_ENVS))
    if unknown:
        parser.error(f"--sb3-envs: unknown env id(s) {unknown}; known: {list(SB3_OTHER_ENVS)}")
    only = set(filter(None, args.only.split(",")))
    unknown = sorted(only - set(SECTIONS))
    if unknown:
        parser.error(f"--only: unknown section(s) {unknown}; known: {[s.name for s in sections]}")
    repeats, inner = (7, 200) if args.quick else (21, 500)
    settings = Settings(quick=args.quick, repeats=repeats, inner=inner, sb3_runs=args.sb3_runs,
                        sb3_envs=args.sb3_envs)
    rows: list = []
    for chosen in sections:
        if (chosen.name in only) if only else chosen.default:
            chosen.run(rows, settings)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"numpy {np.__version__}")
    print(render(rows))
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["section", "case", "subject", "reference", "subject_us", "reference_us", "ratio", "iqr",
                     "repeats"])
    for r in rows:
        writer.writerow([r.section, r.case, r.subject, r.reference, repr(r.subject_us), repr(r.reference_us),
                         repr(r.ratio), repr(r.spread), r.repeats])
    atomic_write_bytes(args.out, buffer.getvalue().encode())
    print(f"\nwrote {args.out}")
    return rows


if __name__ == "__main__":
    main()
