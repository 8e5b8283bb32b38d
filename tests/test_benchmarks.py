"""The benchmark command runs and writes its CSV (timings are not asserted: benchmarks measure, tests don't)."""

import csv

import pytest

from benchmarks.run import main


@pytest.mark.slow
def test_benchmark_command_writes_a_row_per_measurement(tmp_path):
    out = tmp_path / "results.csv"
    rows = main(["--quick", "--only", "qp,batched,certify", "--out", str(out)])
    with open(out, newline="") as handle:
        written = list(csv.DictReader(handle))
    assert len(written) == len(rows) > 0
    assert {row["section"] for row in written} >= {"2 QP", "6 batched shield", "10 certificate"}
    assert all(float(row["ratio"]) > 0 for row in written)
