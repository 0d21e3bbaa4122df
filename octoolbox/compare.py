"""Indirect versus direct: one problem, one initial state, one table and one figure."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .solvers import solve_direct, solve_indirect
from .trajectory import Trajectory

__all__ = ["Comparison", "compare"]


@dataclass(frozen=True)
class Comparison:
    """Result of :func:`compare`; both trajectories and the differences on the common grid.

    Attributes
    ----------
    indirect, direct : Trajectory
        The two solutions on their own meshes.
    t : ndarray, shape (K,)
        The common uniform grid (the problem's ``dt``).
    cost_rel_diff : float
        ``(J_direct - J_indirect) / |J_indirect|``.
    max_dx, max_du, max_dlam : float
        Largest absolute differences on the common grid.
    """

    problem_name: str
    x0: np.ndarray
    indirect: Trajectory
    direct: Trajectory
    t: np.ndarray
    cost_rel_diff: float
    max_dx: float
    max_du: float
    max_dlam: float

    def table(self) -> str:
        """The comparison as a plain-text table."""
        ind, dirc = self.indirect, self.direct
        rows = [
            ("method", "indirect (solve_bvp)", f"direct (trapezoid, N={dirc.t.size - 1})"),
            ("success", str(ind.success), str(dirc.success)),
            ("cost J", f"{ind.cost:.10g}", f"{dirc.cost:.10g}"),
            ("solve time [ms]", f"{1e3 * ind.solve_time:.1f}", f"{1e3 * dirc.solve_time:.1f}"),
            ("iterations", str(ind.niter), str(dirc.niter)),
            ("mesh points", str(ind.t.size), str(dirc.t.size)),
        ]
        width = max(len(r[0]) for r in rows)
        col = max(len(r[1]) for r in rows)
        lines = [f"{self.problem_name}, x0 = {np.array2string(self.x0, precision=4)}"]
        lines += [f"  {a:<{width}}  {b:<{col}}  {c}" for a, b, c in rows]
        lines.append(f"  relative cost difference (direct - indirect) / indirect: {self.cost_rel_diff:+.3e}")
        lines.append(
            f"  on the common grid (dt = {self.t[1] - self.t[0]:g}): max |dx| = {self.max_dx:.3e}, "
            f"max |du| = {self.max_du:.3e}, max |dlam| = {self.max_dlam:.3e}"
        )
        return "\n".join(lines)

    def plot(self):
        """Overlay x, u and lam of both methods; returns the figure."""
        fig = self.indirect.resample().plot(label="indirect")
        self.direct.plot(axes=fig.axes, label="direct", linestyle="--")
        fig.suptitle(f"{self.problem_name}: indirect vs direct, x0 = {np.array2string(self.x0, precision=3)}")
        return fig


def compare(problem, x0, *, N: int | None = None, figure: str | None = None, verbose: bool = True,
            indirect_options: dict | None = None, direct_options: dict | None = None) -> Comparison:
    """Solve ``problem`` from ``x0`` indirectly and directly and compare.

    Parameters
    ----------
    problem : ControlAffineProblem
        Solved as declared (bounds included).
    x0 : array, shape (nx,)
    N : int, optional
        Direct grid intervals (default ``T / dt``).
    figure : str, optional
        Where to save the overlay figure (any matplotlib format).
    verbose : bool
        Print the table.
    indirect_options, direct_options : dict, optional
        Passed to :func:`solve_indirect` and :func:`solve_direct`.
    """
    ind = solve_indirect(problem, x0, **(indirect_options or {}))
    dirc = solve_direct(problem, x0, N, **(direct_options or {}))
    grid = ind.resample()
    xd, ud, lamd = dirc(grid.t)
    cmp = Comparison(
        problem_name=problem.name,
        x0=np.asarray(x0, dtype=float).reshape(-1),
        indirect=ind,
        direct=dirc,
        t=grid.t,
        cost_rel_diff=float((dirc.cost - ind.cost) / abs(ind.cost)) if ind.cost else float("nan"),
        max_dx=float(np.abs(grid.x - xd).max()),
        max_du=float(np.abs(grid.u - ud).max()),
        max_dlam=float(np.abs(grid.lam - lamd).max()),
    )
    if verbose:
        print(cmp.table())
    if figure is not None:
        import matplotlib.pyplot as plt

        fig = cmp.plot()
        fig.savefig(figure, dpi=120)
        plt.close(fig)
    return cmp
