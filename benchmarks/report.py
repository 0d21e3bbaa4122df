"""The report: the targets table, "where the time goes" (each section's prose, in the order below) and
BENCHMARKS.md, with the machine, the load and the package versions of the run."""

from __future__ import annotations

import os
import platform
from pathlib import Path

from . import alternatives, batch, datagen, floor, latency, solvers, training
from .common import Context, Table, cpu_model, versions

PROSE = (floor, latency, batch, datagen, alternatives, training, solvers)  # the order of "where the time goes"


def targets_table(ctx: Context) -> Table:
    tag = " (quick sizes)" if ctx.s.quick else ""
    rows = [[t.what, t.value, t.goal, ("pass" if t.passed else "MISS") + tag] for t in ctx.targets]
    return Table("targets", "every target of the performance issue, measured in this run",
                 ["target", "measured", "goal", "result"], rows)


def where_the_time_goes(ctx: Context) -> list[str]:
    """Where the time goes, from the numbers of this run (nothing when no section measured the floor)."""
    if ctx.floor_values is None:
        return []
    return [line for section in PROSE for line in section.prose(ctx)]


def write_markdown(ctx: Context, path: Path, started: str, load_start: str, load_end: str, wall: float):
    v = versions()
    lines = [
        "# Benchmarks",
        "",
        f"Written by `python benchmarks/bench.py{' --quick' if ctx.s.quick else ''}"
        f"{' --only ' + ctx.args.only if ctx.args.only else ''} --write` on {started} "
        f"({wall / 60:.1f} min).{' QUICK RUN: smoke-test sizes, not the real figures.' if ctx.s.quick else ''}",
        "",
        f"* Machine: {cpu_model()}, {os.cpu_count()} cores, {platform.system()} {platform.release()}",
        f"* Load average (1 / 5 / 15 min) at start {load_start}, at the end {load_end}: on a shared machine other "
        "processes take CPU time, which shows most in the p99 columns.",
        "* Versions: " + ", ".join(f"{k} {val}" for k, val in v.items()),
        "",
        "Every comparison below was measured in this one run, in one process, on this machine. Times are wall-clock "
        "(`time.perf_counter`).",
        "",
        "## Targets",
        "",
        targets_table(ctx).markdown().split("\n", 2)[2],
        "",
        "## Where the time goes",
        "",
        *where_the_time_goes(ctx),
        "",
        "## Tables",
        "",
    ]
    for t in ctx.tables:
        lines += [t.markdown(), ""]
    path.write_text("\n".join(lines))
