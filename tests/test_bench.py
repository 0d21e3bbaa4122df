"""The benchmark suite's quick mode runs every section and prints its tables (not how fast); the suite is one
small module per section behind the one command benchmarks/bench.py."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parent.parent / "benchmarks" / "bench.py"
MAX_LINES = 500
SECTIONS = ("floor", "latency", "alternatives", "batch", "datagen", "scaling", "training", "solvers")


def table_titles(stdout: str) -> dict[str, int]:
    """Section name -> number of Markdown tables printed under a '### section: title' line."""
    lines = stdout.splitlines()
    counts: dict[str, int] = {}
    for i, line in enumerate(lines):
        match = re.match(r"### (\w+): ", line)
        if match and i + 3 < len(lines) and lines[i + 2].startswith("| ") and re.match(r"\| -+ \|", lines[i + 3]):
            counts[match.group(1)] = counts.get(match.group(1), 0) + 1
    return counts


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    report = out / "BENCHMARKS.md"
    proc = subprocess.run(
        [sys.executable, str(BENCH), "--quick", "--cache", str(out / "cache"), "--write", "--output", str(report)],
        capture_output=True, text=True, timeout=900,
    )
    return proc, report


def test_quick_run_prints_a_table_for_every_section(quick_run):
    proc, _ = quick_run
    assert proc.returncode == 0, proc.stderr[-3000:]
    counts = table_titles(proc.stdout)
    for section in SECTIONS:
        assert counts.get(section, 0) >= 1, f"section {section} printed no table:\n{proc.stdout[-3000:]}"
    assert counts["targets"] == 1
    assert "where the time goes" in proc.stdout


def test_quick_run_writes_the_report_with_machine_and_versions(quick_run):
    proc, report = quick_run
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = report.read_text()
    assert text.startswith("# Benchmarks")
    assert "QUICK RUN" in text
    for needle in ("* Machine: ", "cores", "Load average", "python ", "numpy ", "scipy ", "casadi ", "torch ", "osqp ",
                   "qpsolvers ", "## Targets", "## Where the time goes"):
        assert needle in text, needle
    assert set(table_titles(text)) >= set(SECTIONS)


def test_one_section_and_unknown_sections(tmp_path):
    proc = subprocess.run([sys.executable, str(BENCH), "--quick", "--only", "floor", "--cache", str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert set(table_titles(proc.stdout)) == {"floor", "targets"}
    proc = subprocess.run([sys.executable, str(BENCH), "--only", "nonsense"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "invalid choice" in proc.stderr


def test_one_small_module_per_section():
    folder = BENCH.parent
    for path in folder.glob("*.py"):
        assert len(path.read_text().splitlines()) <= MAX_LINES, f"{path.name} is over {MAX_LINES} lines"
    for section in SECTIONS:
        tree = ast.parse((folder / f"{section}.py").read_text())
        functions = {node.name for node in tree.body if isinstance(node, ast.FunctionDef)}
        assert "run" in functions, f"benchmarks/{section}.py has no run(ctx)"


@pytest.mark.slow
def test_the_sampled_benchmark_prints_the_attitude_row(tmp_path):
    """``python -m benchmarks.sampled --attitude N`` on a handful of states: both CoNNs' rows, their gaps to
    the sampled-data limit finite and the sampled CoNN's QP step timed (not how good or fast)."""
    proc = subprocess.run([sys.executable, "-m", "benchmarks.sampled", "--attitude", "4", "--attitude-tests", "1",
                           "--workers", "1"], capture_output=True, text=True, timeout=600, cwd=BENCH.parent.parent)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = {line.split()[0] + " " + line.split()[1]: line for line in proc.stdout.splitlines()
            if re.match(r"(sampled|continuous) CoNN ", line)}
    assert set(rows) == {"sampled CoNN", "continuous CoNN"}
    for line in rows.values():
        gaps = re.findall(r"([+-]\d+\.\d+)%", line)
        assert len(gaps) == 3 and all(np.isfinite(float(g)) for g in gaps), line
        assert "4 (0 failed)" in line and line.rstrip().endswith("us"), line
    assert "sampled-data limits" in proc.stdout


def test_the_study_benchmarks_count_gaps_where_the_expert_reached():
    """benchmarks.refine / retrain print a study's test rows: where the expert did not reach the target (the report's
    J_expert is NaN) the state counts for neither reach nor gaps, as in the study's own figures."""
    sys.path.insert(0, str(BENCH.parent.parent))
    from benchmarks.refine import _row

    J = np.array([1.1, 2.0, 18.0, 5.0])
    reached = np.array([True, True, False, True])
    J_expert = np.array([1.0, 2.0, np.nan, 4.0])
    J_limit = np.array([1.0, np.nan, 1.0, 4.0])
    label, reach, median, p95, worst, worst_abs, median_limit, p95_limit = _row("m", J, reached, J_expert, J_limit)
    assert label == "m" and reach == "100 %"
    assert median == "+10.00 %" and worst == "+25.00 %" and worst_abs == "+25.00 %"
    assert p95 == f"{100 * np.percentile([0.1, 0.0, 0.25], 95):+.2f} %"
    assert median_limit == "+17.50 %" and p95_limit == f"{100 * np.percentile([0.1, 0.25], 95):+.2f} %"
    assert _row("m", J, reached, np.full(4, np.nan), J_limit)[1:] == ["-"] * 7
    # a loop cheaper than the expert: the largest gap and the largest abs(gap) differ (paper_1d's row is on abs)
    cheaper = _row("m", np.array([0.7, 2.0, 18.0, 5.0]), reached, J_expert, J_limit)
    assert cheaper[4] == "+25.00 %" and cheaper[5] == "+30.00 %"
