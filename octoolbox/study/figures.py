"""The figures of a study, drawn from the closed loops it stored (nothing is simulated again).

``loss_NAME.png`` (training history of each variant), ``unseen_x0_X.png`` (each unseen state:
the CoNN closed loops over the open-loop indirect solution), ``constrained_x0_X.png`` (each
bounded state: over the direct-collocation solution), ``disturbance.png`` (the disturbance
runs), ``gaps.png`` (the distribution of the test states' cost gaps per variant) and, for
``nx >= 2``, ``phase.png`` (the test closed loops in the plane of the first two states). ``X`` is the state, entries joined by ``_``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .evaluate import EXPERT, TEST_SECTIONS
from .spec import format_state, state_tag

__all__ = ["draw_figures"]

DPI = 110


def draw_figures(study, ev, models: dict, out: Path, report: dict | None = None) -> list[Path]:
    """Write every figure of ``study`` from the evaluation ``ev`` to ``out``; returns the paths.

    Parameters
    ----------
    study : Study
    ev : Evaluation
        The stored runs (and the direct-collocation solutions of the bounded states).
    models : dict
        Variant name -> trained CoNN (for the loss histories).
    out : Path
    report : dict, optional
        The report's sections: with it, ``gaps.png`` (the distribution of the cost gaps of
        every test-state section, one curve per variant).
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    import octoolbox as ot

    labels = {v.name: v.label for v in study.network.variants}
    problem = ev.problem
    paths = []

    def save(fig, name):
        path = out / name
        fig.savefig(path, dpi=DPI)
        plt.close(fig)
        paths.append(path)

    for key, model in models.items():
        save(ot.plot_history(model), f"loss_{key}.png")
    for x0 in study.unseen:
        ind = ot.solve_indirect(problem, np.array(x0))
        runs = [(labels[k], ev.run(k, x0)) for k in models if ev.has(k, x0)]
        save(_overlay(runs, ind, "solve_bvp", f"{problem.name}: unseen x0 = {format_state(x0)}, unconstrained"),
             f"unseen_x0_{state_tag(x0)}.png")
    for x0 in study.bounded:
        runs = [(labels[k], ev.run(k, x0, True)) for k in models if ev.has(k, x0, True)]
        save(_overlay(runs, ev.directs[x0], "direct collocation",
                      f"{problem.name}: constrained x0 = {format_state(x0)}, {_bounds(ev.bounded)}"),
             f"constrained_x0_{state_tag(x0)}.png")
    if study.disturbance:
        fig, axes = plt.subplots(2, len(study.disturbance), figsize=(11, 5), constrained_layout=True, squeeze=False)
        for col, run in enumerate(study.disturbance):
            for key in [k for k in models if ev.has(k, run.x0, run.bounded, True)]:
                ev.run(key, run.x0, run.bounded, True).plot(axes=axes[:, col], label=labels[key])
            axes[0, col].set_title(f"x0 = {format_state(run.x0)}{', constrained' if run.bounded else ', unconstrained'}")
        fig.suptitle(f"{problem.name}: the paper's disturbances")
        save(fig, "disturbance.png")
    if problem.nx >= 2 and len(ev.tests):
        save(_phase(study, ev, models, labels), "phase.png")
    if report is not None:
        fig = _gap_distribution(report, labels)
        if fig is not None:
            save(fig, "gaps.png")
    return paths


def _gap_distribution(report: dict, labels: dict):
    """Sorted cost gaps per variant (empirical distribution), one panel per test-state section:
    vs the open-loop optimum J* where the study measured it, else vs the expert."""
    import matplotlib.pyplot as plt

    panels = [(name, title) for name, _, _, title in TEST_SECTIONS if name in report]
    if not panels:
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 3.6), constrained_layout=True, squeeze=False)
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    colour = {key: cycle[i % len(cycle)] for i, key in enumerate(labels)}  # one colour per variant in every panel
    for ax, (name, title) in zip(axes[0], panels):
        sec = report[name]
        vs_optimum = "J_optimum" in sec
        for key in [k for k in labels if k in sec]:
            gaps = np.asarray(sec[key]["gap_vs_optimum" if vs_optimum else "gap"], dtype=float)
            gaps = np.sort(gaps[np.isfinite(gaps)])
            if gaps.size:
                ax.step(100 * gaps, np.arange(1, gaps.size + 1) / gaps.size, where="post", label=labels[key],
                        color=colour[key])
        ax.set_xscale("symlog", linthresh=0.1)
        ax.set_xlabel(f"cost gap vs {'J*(x0)' if vs_optimum else 'the expert'} [%]")
        ax.set_ylabel("fraction of states")
        ax.set_title(f"{title} ({len(sec['x0'])} states)", fontsize="medium")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize="small")
    fig.suptitle(f"{report['problem']}: distribution of the closed-loop cost gaps")
    return fig


def _bounds(bounded) -> str:
    lo, hi = np.asarray(bounded.u_min, dtype=float), np.asarray(bounded.u_max, dtype=float)
    if np.array_equal(lo, -hi):
        return f"|u| <= {float(hi[0]) if np.all(hi == hi[0]) else hi.tolist()}"
    return f"u in [{lo.tolist()}, {hi.tolist()}]"


def _overlay(runs, reference, ref_label: str, title: str):
    """Closed loops (label, ClosedLoop) with an open-loop reference trajectory: every state and input."""
    fig = None
    for label, run in runs:
        fig = run.plot(axes=None if fig is None else fig.axes, label=label)
    for ax, values, name in ((fig.axes[0], reference.x, "x"), (fig.axes[1], reference.u, "u")):
        values = np.asarray(values).reshape(len(reference.t), -1)
        for i in range(values.shape[1]):
            label = ref_label if values.shape[1] == 1 else f"{ref_label} {name}[{i}]"
            ax.plot(reference.t, values[:, i], "k:", label=label)
    for ax in fig.axes:
        ax.legend(fontsize="small")
    fig.suptitle(title)
    return fig


def _phase(study, ev, models, labels):
    """The test closed loops in the (x[0], x[1]) plane: one panel per controller, a second row
    on the bounded problem when the study runs the tests there too."""
    import matplotlib.pyplot as plt

    controllers = [(EXPERT, "expert in the loop")] + [(k, labels[k]) for k in models]
    rows = [False, True] if ev.bounded_tests is not None and len(ev.bounded_tests) else [False]
    fig, axes = plt.subplots(len(rows), len(controllers), figsize=(4 * len(controllers), 3.6 * len(rows)),
                             constrained_layout=True, squeeze=False, sharex=True, sharey=True)
    target = np.asarray(ev.problem.x_target, dtype=float)
    lo, hi = study.training.low, study.training.high  # the training box, dashed
    for r, bounded in enumerate(rows):
        for c, (key, label) in enumerate(controllers):
            ax = axes[r, c]
            states = ev.bounded_tests if bounded else ev.tests
            for x0 in states:
                if not ev.has(key, x0, bounded):  # a variant of constrained data on the unbounded problem
                    continue
                run = ev.run(key, x0, bounded)
                x = getattr(run, "x", None)
                if x is None:  # a failed expert solve: no trajectory
                    continue
                reached = run.final_distance <= study.settle_tol
                ax.plot(x[:, 0], x[:, 1], lw=0.7, color="tab:blue" if reached else "tab:red", alpha=0.7)
                ax.plot(x[0, 0], x[0, 1], ".", color="k", ms=3)
            if not any(ev.has(key, x0, bounded) for x0 in states):
                ax.text(0.5, 0.5, "serves the bounded problem only", transform=ax.transAxes, ha="center", va="center",
                        color="0.4")
            ax.plot(target[0], target[1], "k+", ms=10)
            ax.plot([lo[0], hi[0], hi[0], lo[0], lo[0]], [lo[1], lo[1], hi[1], hi[1], lo[1]], "k--", lw=0.6)
            # the box and half its width around it: a run that diverges leaves the frame, not the scale
            width = 0.5 * (np.array(hi[:2]) - np.array(lo[:2]))
            ax.set_xlim(lo[0] - width[0], hi[0] + width[0])
            ax.set_ylim(lo[1] - width[1], hi[1] + width[1])
            ax.set_title(f"{label}{', bounded' if bounded else ''}", fontsize="medium")
            if r == len(rows) - 1:
                ax.set_xlabel("x[0]")
            if c == 0:
                ax.set_ylabel("x[1]")
            ax.grid(True, alpha=0.3)
    fig.suptitle(f"{ev.problem.name}: closed loops from the {len(ev.tests)} test states "
                 f"(red: |x(T)| > {study.settle_tol:g}; dashed: the training box; shown: half its width around it)")
    return fig
