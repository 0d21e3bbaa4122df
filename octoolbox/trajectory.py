"""The one result type of the open-loop solvers."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable, Optional

import numpy as np

__all__ = ["HORIZON_TOL", "Trajectory", "tail_rate"]

Interpolant = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


#: A tail rate (:func:`tail_rate`) at or below this is negligible: ``solve_indirect(...,
#: horizon="auto")`` extends T until it is (van der Pol from (3, 3): T = 10 s has 2e-2 and a
#: cost 0.4 % high, T = 15 s has 2e-6 and a cost within 4e-7 of the infinite horizon).
HORIZON_TOL = 1e-4


def tail_rate(rates) -> float:
    """``L(T) / L(0)`` from running-cost rates along a trajectory (first and last entries).

    0 when the trajectory starts at rest on the target, NaN when either end is not finite.
    """
    rates = np.asarray(rates, dtype=float).ravel()
    if rates.size == 0 or not np.isfinite(rates[[0, -1]]).all():
        return float("nan")
    if rates[0] > 0:
        return float(rates[-1] / rates[0])
    return 0.0 if rates[-1] == 0 else float("inf")


@dataclass(frozen=True, eq=False)
class Trajectory:
    """An open-loop optimal trajectory from one solver.

    ``success`` means the same for every method: the solver reported convergence to its
    tolerance *and* the result satisfies the boundary conditions. A failed solve still
    returns its last iterate, with ``success=False`` and the solver's ``message``.

    Attributes
    ----------
    t : ndarray, shape (K,)
        The method's own mesh (solve_bvp's adapted mesh, or the collocation grid).
    x : ndarray, shape (K, nx)
    u : ndarray, shape (K, nu)
    lam : ndarray, shape (K, nx)
        Co-state, in the PMP convention ``lam = dV/dx`` along the optimal path.
    cost : float
        ``J`` computed accurately for the method (quadrature on the indirect solver's
        mesh; the NLP objective for the direct solver).
    success : bool
    status : int
        The solver's own status code (0 for success in solve_bvp's convention).
    message : str
    solve_time : float
        Wall time in seconds.
    method : str
        ``"indirect"`` or ``"direct"``.
    T, dt : float
        The problem's horizon and uniform grid step (used by :meth:`resample`).
    niter : int
        Iterations (solve_bvp's, summed over continuation steps, or IPOPT's).
    info : dict
        Method-specific details (continuation steps used, mesh sizes, ...).
    tail_rate : float
        The horizon check: the running-cost rate at ``T`` relative to its value at ``t = 0``
        (:func:`tail_rate`). ``T`` stands in for infinity only where this is negligible
        (a value of 1e-3 means the cost still accrues at 0.1 % of its initial rate at ``T``).
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    lam: np.ndarray
    cost: float
    success: bool
    status: int
    message: str
    solve_time: float
    method: str
    T: float
    dt: float
    niter: int = 0
    problem_name: str = ""
    info: dict = field(default_factory=dict)
    tail_rate: float = float("nan")
    interpolant: Optional[Interpolant] = field(default=None, repr=False)

    @property
    def mesh(self) -> np.ndarray:
        """The method's own mesh (same as ``t``)."""
        return self.t

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Evaluate ``(x, u, lam)`` at times ``t``, each of shape (len(t), n).

        Uses the method's own interpolant where it has one (solve_bvp's cubic), else
        piecewise-linear interpolation on the mesh.
        """
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if self.interpolant is not None:
            return self.interpolant(t)
        return self._values(t)

    def _values(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(x, u, lam)`` at ``t`` by piecewise-linear interpolation on the mesh."""

        def interp(values: np.ndarray) -> np.ndarray:
            return np.stack([np.interp(t, self.t, values[:, i]) for i in range(values.shape[1])], axis=1)

        return interp(self.x), interp(self.u), interp(self.lam)

    def resample(self, dt: float | None = None) -> "Trajectory":
        """This trajectory on the uniform grid ``0, dt, ..., T`` (default: the problem's ``dt``)."""
        step = self.dt if dt is None else float(dt)
        n = int(round(self.T / step))
        if n < 1 or abs(n * step - self.T) > 1e-9 * self.T:
            raise ValueError(f"dt: T / dt must be a positive integer, got T = {self.T}, dt = {step}; choose dt = T / N")
        t = np.linspace(0.0, self.T, n + 1)
        x, u, lam = self(t)
        return replace(self, t=t, x=x, u=u, lam=lam, info={**self.info, "resampled_from": self.t.size})

    def thinned(self) -> "Trajectory":
        """Every other mesh node (and the last): a cheaper seed for another solve."""
        keep = np.unique(np.r_[np.arange(0, self.t.size, 2), self.t.size - 1])
        return replace(self, t=self.t[keep], x=self.x[keep], u=self.u[keep], lam=self.lam[keep], interpolant=None)

    def plot(self, axes=None, *, label: str | None = None, **line_kwargs):
        """Plot x, u and lam against t in three stacked axes; returns the figure.

        Pass ``axes`` (three Axes) to overlay on an existing figure.
        """
        import matplotlib.pyplot as plt

        if axes is None:
            fig, axes = plt.subplots(3, 1, sharex=True, figsize=(7, 7), constrained_layout=True)
        else:
            fig = axes[0].figure
        label = label or self.method
        for ax, values, name in zip(axes, (self.x, self.u, self.lam), ("x", "u", "lam")):
            held = name == "u" and self.info.get("hold", False)  # zero-order-hold inputs as steps
            for i in range(values.shape[1]):
                suffix = f"[{i}]" if values.shape[1] > 1 else ""
                kwargs = {"drawstyle": "steps-post", **line_kwargs} if held else line_kwargs
                ax.plot(self.t, values[:, i], label=f"{label} {name}{suffix}", **kwargs)
            ax.set_ylabel(name)
            ax.grid(True, alpha=0.3)
        axes[-1].set_xlabel("t [s]")
        for ax in axes:
            ax.legend(fontsize="small", loc="best")
        return fig
