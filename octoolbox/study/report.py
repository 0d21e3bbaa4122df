"""Acceptance rows from a study's targets, and the printed report.

Sections and metrics a :class:`~octoolbox.study.spec.Target` can name (``SECTION.METRIC``):

``interior``, ``wide`` (the test states, those of the wider box; one row per variant)
    ``median_abs_gap``, ``max_abs_gap``, ``median_gap``, ``p95_gap``, ``max_final_distance``,
    ``reached_fraction`` (``|x(T)| <= settle_tol``), ``bounds_held_all``.
``interior_constrained``, ``wide_constrained`` (the test states, those of the wider box, on the bounded problem; per variant)
    the same numbers, their gaps over the states from which the reference reached the target,
    ``reached_where_expert_reached``, and over the states
    whose reference input lies on a bound for at least ``study.active_time`` seconds
    (``median_gap_active``, ``p95_gap_active``, ``reached_where_active``); in the text also
    ``expert_reached_fraction`` and ``n_active``.

Gaps are vs the expert's closed loop; a study with ``expert_runs`` also measures every test
state against the open-loop optimum ``J*(x0)``: ``median_gap_vs_optimum``, ``p95_gap_vs_optimum``,
``max_abs_gap_vs_optimum`` (and ``expert_vs_optimum_median``, ``expert_vs_optimum_max`` tell
how far the expert's closed loop is from it); the bound-active numbers are then vs ``J*``.
A study with ``limit_runs`` measures every variant against the sampled-data limit of the
first ``limit_runs`` states of each set: ``median_gap_vs_limit``, ``p95_gap_vs_limit``,
``max_abs_gap_vs_limit`` (and ``expert_median_gap_vs_limit`` and the like for the expert).
``unseen``, ``constrained``, ``disturbance``, ``sampled_limit`` (one row per state and variant)
    ``J``, ``gap``, ``abs_gap``, ``J_ratio`` (``J / J_expert``), ``final_distance``,
    ``bounds_held``, ``max_dist_to_direct`` (constrained), ``J_over_limit``
    (sampled_limit: ``J / J_sampled_limit``), or a number of the state's row (``J_expert``).
Any section
    ``variants_passing``: the variants all of whose earlier rows of the section passed
    (one row, e.g. ``"unseen.variants_passing non-empty"``).

A gap is ``(J_CoNN - J_expert) / J_expert`` over the closed loop. A target of a section the
study does not run (no states, or no bounded tests) gives no row.
"""

from __future__ import annotations

import numpy as np

from .evaluate import TEST_SECTIONS
from .spec import format_state

__all__ = ["acceptance", "format_report"]

#: Sections with one number per variant over all test states (their rows do not loop over states).
AGGREGATE = tuple(name for name, *_ in TEST_SECTIONS)

_DERIVED = {
    "abs_gap": lambda row, v: abs(v["gap"]),
    "J_ratio": lambda row, v: v["J"] / row["J_expert"],
    "J_over_limit": lambda row, v: v["J"] / row["J_sampled_limit"],
}


def _variant_numbers(section: str, row: dict, variant: str) -> dict:
    if section == "sampled_limit":
        return {"J": row[f"J_{variant}"]}
    return row[variant]


def _has(section: str, row: dict, variant: str) -> bool:
    """Whether ``row`` has numbers of ``variant``."""
    return f"J_{variant}" in row if section == "sampled_limit" else variant in row


def _metric(section: str, row: dict, variant: str, name: str):
    numbers = _variant_numbers(section, row, variant)
    if name in _DERIVED:
        return _DERIVED[name](row, numbers)
    if name in numbers:
        return numbers[name]
    if name in row:
        return row[name]
    raise KeyError(f"target: section {section!r} has no metric {name!r}; see octoolbox.study.report")


def _value(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def _context(study, report, section: str, row: dict, variant: str) -> dict:
    ctx = {k: v for k, v in row.items() if np.isscalar(v)}
    ctx.update({k: v for k, v in _variant_numbers(section, row, variant).items() if np.isscalar(v)})
    states = row if section in AGGREGATE and "x0" in row else report["interior"]  # {n}: the section's test states
    ctx.update(variant=variant, n=len(states["x0"]), settle_tol=study.settle_tol,
               bounded_note=" (constrained)" if row.get("constrained") else "")
    if "x0" in row and section not in AGGREGATE:
        ctx["x0"] = format_state(row["x0"])
    return ctx


def _rows_of(report, section: str) -> list:
    if section in AGGREGATE:
        return [report[section]] if section in report else []
    return list(report.get(section) or [])


def _groups(targets):
    """Consecutive targets of one block (the test-state sections together, else one section)
    and one order, with ``variants_passing`` targets on their own."""
    groups = []
    for t in targets:
        block = "tests" if t.section in AGGREGATE else t.section
        key = (block, t.order, t.clauses[0].metric == "variants_passing")
        if groups and groups[-1][0] == key and not key[2]:
            groups[-1][1].append(t)
        else:
            groups.append((key, [t]))
    return [g for _, g in groups]


def acceptance(study, report: dict, variants) -> list[dict]:
    """The acceptance rows of ``study.targets`` on ``report``.

    Returns
    -------
    list of dict
        ``{"criterion", "value", "target", "pass"}`` per row, in the order of the targets.
    """
    rows: list[dict] = []
    passed: dict = {}  # section -> variant -> all rows passed so far

    def add(t, section, row, variant):
        if not _has(section, row, variant):  # e.g. a variant of constrained data on the unbounded problem
            return
        if t.variants is not None and variant not in t.variants:
            return
        values = [_metric(section, row, variant, c.metric) for c in t.clauses]
        ok = all(c.holds(v) for c, v in zip(t.clauses, values))
        rows.append({"criterion": t.text.format(**_context(study, report, section, row, variant)),
                     "value": _value(values[0]), "target": t.target_text, "pass": bool(ok)})
        if t.clauses[0].op != "reported":
            slot = passed.setdefault(section, {})
            slot[variant] = slot.get(variant, True) and bool(ok)

    for group in _groups(study.targets):
        first = group[0]
        if first.clauses[0].metric == "variants_passing":
            slot = passed.get(first.section)
            if slot:
                value = [v for v in variants if slot.get(v)]
                rows.append({"criterion": first.text, "value": value, "target": first.target_text,
                             "pass": first.clauses[0].holds(value)})
            continue
        if first.section in AGGREGATE:
            for variant in variants:
                for t in group:
                    for row in _rows_of(report, t.section):
                        add(t, t.section, row, variant)
            continue
        section_rows = _rows_of(report, first.section)
        if first.order == "variant":
            for variant in variants:
                for row in section_rows:
                    for t in group:
                        add(t, t.section, row, variant)
        else:
            for row in section_rows:
                for variant in variants:
                    for t in group:
                        add(t, t.section, row, variant)
    return rows


# ------------------------------------------------------------------------------ printing
def _pct(a, b) -> str:
    return f"{100 * (a / b - 1):+.2f} %"


def _bound_text(row) -> str:
    if "u_min" in row:
        return f"u in [{row['u_min']}, {row['u_max']}]"
    return f"|u| <= {row['u_max']}"


def _test_lines(report: dict, name: str, title: str, variants) -> list[str]:
    """The lines of one test-state section (nothing when the study did not run it)."""
    sec = report.get(name)
    if sec is None:
        return []
    n = len(sec["x0"])
    head = f"{title}: {n} states, gaps vs the expert in the loop" + (f" (from {sec['n_expert']})" if sec["n_expert"] < n else "")
    if "u_min" in sec:
        head += (f"; u in [{sec['u_min']}, {sec['u_max']}], reference reached {100 * sec['expert_reached_fraction']:.0f} %, "
                 f"{sec['n_active']} with a bound active >= {report['study'].get('active_time', 0.2):g} s")
    if "expert_median_gap_vs_limit" in sec:
        head += (f"; expert vs the sampled-data limit ({sec['expert_n_gap_vs_limit']}): median "
                 f"{sec['expert_median_gap_vs_limit']:+.2e}, max {sec['expert_max_abs_gap_vs_limit']:.2e}")
    if sec.get("expert_checked"):
        head += (f"; expert closed loop vs J* on {sec['expert_checked']}: median {sec['expert_vs_optimum_median']:+.2e}, "
                 f"max {sec['expert_vs_optimum_max']:+.2e}")
    lines = [head]
    for key in [k for k in variants if k in sec]:
        r = sec[key]
        text = (f"  {key:<8} reached {100 * r['reached_fraction']:.0f} %, median gap {r['median_gap']:+.2e}, "
                f"p95 {r['p95_gap']:+.2e}, max |gap| {r['max_abs_gap']:.2e}, max |x(T)| {r['max_final_distance']:.1e}")
        if "median_gap_vs_optimum" in r:
            text += f"; vs J*: median {r['median_gap_vs_optimum']:+.2e}, p95 {r['p95_gap_vs_optimum']:+.2e}"
        if "median_gap_vs_limit" in r:
            text += (f"; vs the sampled-data limit ({r['n_gap_vs_limit']}): median {r['median_gap_vs_limit']:+.2e}, "
                     f"max {r['max_abs_gap_vs_limit']:.2e}")
        if "u_min" in sec:
            text += (f"; bounds held {r['bounds_held_all']}; bound active: median gap {r['median_gap_active']:+.2e}, "
                     f"p95 {r['p95_gap_active']:+.2e}, reached {100 * r['reached_where_active']:.0f} %")
        lines.append(text)
    return lines


def format_report(report: dict) -> str:
    """The report as a printed table (every section the study ran, then the acceptance rows)."""
    variants = [v["name"] for v in report["study"]["network"]["variants"]]
    lines = [f"octoolbox reproduce {report['problem']}{' (quick)' if report.get('quick') else ''}"]
    st = report.get("stages_s", {})
    lines.append("stages [s]: " + ", ".join(f"{k} {v:.1f}" for k, v in st.items()))
    ds = report.get("dataset", {})
    if ds:
        lines.append(f"dataset: {ds['solved']} solved, {ds['failed']} failed, {ds['points_per_trajectory']} points each")
    for key, title in (("dataset_constrained", "constrained dataset (bounded TPBVP)"),
                       ("dataset_sampled", "sampled dataset (sampled problem, discrete co-states)"),
                       ("dataset_sampled_constrained", "sampled constrained dataset (bounded sampled problem)")):
        dc = report.get(key)
        if dc:
            lines.append(f"{title}: {dc['solved']} solved, {dc['failed']} failed"
                         + "".join(f"; x0 = {format_state(f['x0'])}: {f['message'][:60]}" for f in dc["failures"][:3]))
    for name, info in report.get("selection", {}).items():  # Variant(seeds=k, alternatives=...): the training kept
        settings = info.get("settings") or [{}] * len(info["scores"])
        tag = lambda i: ", ".join(f"{k} {v}" for k, v in settings[i].items())  # noqa: E731
        scores = ", ".join(f"{s['score']:.4f}" + (f" ({tag(i)})" if settings[i] else "") for i, s in enumerate(info["scores"]))
        chosen = info["chosen"]
        lines.append(f"selection: {name} kept seed {info['seeds'][chosen]}" + (f" ({tag(chosen)})" if settings[chosen] else "")
                     + f" of {len(info['scores'])} by its closed loops from the training states (scores {scores}; lower is better)")
    for name, _, _, title in TEST_SECTIONS:
        lines += _test_lines(report, name, title, variants)
    for row in report["unseen"]:
        lines.append(f"unseen x0 = {format_state(row['x0'])}: J_expert {row['J_expert']:.4f}  " + "  ".join(
            f"{k} J {row[k]['J']:.4f} ({100 * row[k]['gap']:+.2f} %, |x(T)| {row[k]['final_distance']:.1e})"
            for k in variants if k in row))
    for row in report["constrained"]:
        lines.append(f"constrained x0 = {format_state(row['x0'])}, {_bound_text(row)}: J_expert {row['J_expert']:.4f}, "
                     f"direct (open loop) {row['J_direct_open_loop']:.4f}  " + "  ".join(
                         f"{k} J {row[k]['J']:.4f} ({100 * row[k]['gap']:+.3f} %, bounds held {row[k]['bounds_held']}, "
                         f"max |x - x_direct| {row[k]['max_dist_to_direct']:.2e})" for k in variants if k in row))
    for row in report["disturbance"]:
        lines.append(f"disturbance x0 = {format_state(row['x0'])}{' constrained' if row['constrained'] else ''}: expert |x(10)| "
                     f"{row['expert_final_distance']:.1e}  " + "  ".join(
                         f"{k} |x(10)| {row[k]['final_distance']:.1e} J {row[k]['J']:.4f}" for k in variants if k in row))
    if report["sampled_limit"]:
        lines.append("sampled-data limit (best zero-order-hold input sequence, same integration):")
        for row in report["sampled_limit"]:
            limit = row["J_sampled_limit"]
            lines.append(f"  x0 = {format_state(row['x0'])}{' constrained' if row['constrained'] else ''}: "
                         f"J_limit {limit:.4f}, expert {row['J_expert']:.4f} ({_pct(row['J_expert'], limit)}), " + ", ".join(
                             f"{k} {row[f'J_{k}']:.4f} ({_pct(row[f'J_{k}'], limit)})" for k in variants if f"J_{k}" in row))
    lines.append("acceptance:")
    for row in report["acceptance"]:
        value = row["value"]
        text = f"{value:.3e}" if isinstance(value, float) else str(value)
        lines.append(f"  [{'pass' if row['pass'] else 'MISS'}] {row['criterion']}: {text} (target {row['target']})")
    return "\n".join(lines)
