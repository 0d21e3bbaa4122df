"""Wall-clock limits of the solvers.

Every solver call runs under a time limit and returns ``success=False`` with the reason when
it reaches it: IPOPT through :class:`IpoptDeadline`, its iteration callback (checked between
iterations), ``solve_bvp`` through a check in every right-hand-side evaluation
(:mod:`~octoolbox.solvers.canonical`).
"""

from __future__ import annotations

import time

import casadi as ca

from ..validation import is_number

__all__ = ["IpoptDeadline", "check_time_limit"]


class IpoptDeadline(ca.Callback):
    """IPOPT iteration callback that asks IPOPT to stop once ``deadline`` has passed
    (``time.perf_counter()`` seconds; set before each solve)."""

    def __init__(self, nw: int, ng: int):
        ca.Callback.__init__(self)
        self._sizes = {"x": nw, "lam_x": nw, "g": ng, "lam_g": ng, "f": 1}
        self.deadline = float("inf")
        self.reached = False
        self.construct("deadline", {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "stop"

    def get_sparsity_in(self, i):
        n = self._sizes.get(ca.nlpsol_out(i), 0)
        return ca.Sparsity.dense(n, 1) if n else ca.Sparsity(0, 0)

    def eval(self, arg):
        self.reached = time.perf_counter() > self.deadline
        return [1 if self.reached else 0]


def check_time_limit(value, arg: str = "time_limit") -> float:
    """``value`` as a positive number of seconds (``None`` for no limit: ``inf``)."""
    if value is None:
        return float("inf")
    if not is_number(value) or not value > 0:
        raise ValueError(f"{arg}: expected a positive number of seconds or None (no limit), got {value!r}")
    return float(value)
