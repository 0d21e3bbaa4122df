"""Hostile inputs: property tests of the controller, a fuzz test of problem declarations,
the command line given bad files and numbers, and the error messages of damaged artifacts.

* Controller: for random control-affine problems (nx, nu = 1..3, constant or state-dependent
  g(x), finite, one-sided, infinite and degenerate bounds, positive definite R up to
  cond 1e6) and random states and co-states, every QP backend returns an input inside the
  bounds (no tolerance) that satisfies the box-QP KKT conditions (natural residual
  ``u - clip(u - (R u + q))``) to 1e-6 relative to ``|q|``; a NaN or inf in the state raises.
* Declarations: random shapes, values and expressions either build a problem whose PMP
  conditions derive and whose split ``f(x) + g(x) u`` reproduces ``xdot``, or raise a
  ``ProblemDefinitionError`` (``TypeError`` for unknown fields) whose message starts with the
  argument it names, never another exception.

``HYPOTHESIS_PROFILE=long`` (tests/conftest.py) runs 10,000 examples per property test.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import pytest
import qpsolvers
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st

import octoolbox as ot
from octoolbox import CoNNController, ControlAffineProblem

HAVE_QUADPROG = "quadprog" in qpsolvers.available_solvers
BACKENDS = ("osqp", "clip") + (("quadprog",) if HAVE_QUADPROG else ())
HOSTILE = settings(suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def kkt_residual(P, q, lb, ub, u):
    """Natural residual of the box QP: zero exactly at the minimiser."""
    return float(np.abs(u - np.clip(u - (P @ u + q), lb, ub)).max())


# ================================================================= controller properties
@st.composite
def bound_pairs(draw):
    """One input's bounds: a box, one-sided, none, or a single point."""
    kind = draw(st.sampled_from(["box", "box", "lower", "upper", "free", "point"]))
    a, b = sorted(draw(st.tuples(st.floats(-5, 5), st.floats(-5, 5))))
    return {"box": (a, b), "lower": (a, np.inf), "upper": (-np.inf, b), "free": (-np.inf, np.inf),
            "point": (a, a)}[kind]


@dataclass(frozen=True)
class ControlCase:
    nx: int
    nu: int
    seed: int
    state_dependent: bool
    diagonal: bool
    log_cond: float
    log_scale: float
    lb: tuple
    ub: tuple
    u_target: tuple
    x: tuple
    lam: tuple


@st.composite
def control_cases(draw):
    nx, nu = draw(st.integers(1, 3)), draw(st.integers(1, 3))
    bounds = [draw(bound_pairs()) for _ in range(nu)]
    # u_target anywhere in the box, so that the box need not contain 0
    u_target = [float(np.clip(draw(st.floats(-5, 5)), lo, hi)) for lo, hi in bounds]
    return ControlCase(
        nx=nx, nu=nu, seed=draw(st.integers(0, 2**32 - 1)), state_dependent=draw(st.booleans()),
        diagonal=draw(st.booleans()), log_cond=draw(st.floats(0.0, 6.0)), log_scale=draw(st.floats(-2.0, 2.0)),
        lb=tuple(lo for lo, _ in bounds), ub=tuple(hi for _, hi in bounds), u_target=tuple(u_target),
        x=tuple(draw(st.lists(st.floats(-10, 10), min_size=nx, max_size=nx))),
        lam=tuple(draw(st.lists(st.floats(-1e3, 1e3), min_size=nx, max_size=nx))),
    )


def weight_matrix(rng, nu, log_cond, log_scale, diagonal):
    """Positive definite R with eigenvalues 10**log_scale * [1 .. 10**-log_cond]."""
    eig = 10.0**log_scale * 10.0 ** (-log_cond * np.linspace(0.0, 1.0, nu))
    if diagonal:
        return np.diag(rng.permutation(eig))
    V, r = np.linalg.qr(rng.normal(size=(nu, nu)))
    R = (V * np.sign(np.diag(r))) @ np.diag(eig) @ (V * np.sign(np.diag(r))).T
    return 0.5 * (R + R.T)


def control_problem(case):
    """xdot = A x + sin(x)/2 + g(x) u - g(0) u_t: an equilibrium at (0, u_t); g(x) = G0 + G1 sin(x_0) + G2 x_last^2.

    Returns the problem and the NumPy g(x) of the same seed (an independent reference)."""
    rng = np.random.default_rng(case.seed)
    nx, nu = case.nx, case.nu
    A, G0 = rng.normal(size=(nx, nx)), rng.normal(size=(nx, nu))
    G1, G2 = (rng.normal(size=(nx, nu)), 0.1 * rng.normal(size=(nx, nu))) if case.state_dependent else (0 * G0, 0 * G0)
    R = weight_matrix(rng, nu, case.log_cond, case.log_scale, case.diagonal)
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    g_sym = ca.DM(G0) + ca.DM(G1) * ca.sin(x[0]) + ca.DM(G2) * x[nx - 1] ** 2
    ut = np.array(case.u_target)
    xdot = ca.mtimes(ca.DM(A), x) + 0.5 * ca.sin(x) + ca.mtimes(g_sym, u) - ca.DM(G0 @ ut)
    problem = ControlAffineProblem(x, u, xdot, Q=np.eye(nx), R=R, u_min=list(case.lb), u_max=list(case.ub),
                                   u_target=ut, T=1.0, dt=0.1, name="hostile_control")

    def g_numeric(xv):
        return G0 + G1 * np.sin(xv[0]) + G2 * xv[nx - 1] ** 2

    return problem, g_numeric


@HOSTILE
@given(case=control_cases(), bad_index=st.integers(0, 2), bad_value=st.sampled_from([np.nan, np.inf, -np.inf]))
@example(  # an ill-conditioned non-diagonal R, a degenerate bound and a one-sided one
    case=ControlCase(nx=2, nu=3, seed=7, state_dependent=True, diagonal=False, log_cond=6.0, log_scale=-2.0,
                     lb=(-1.0, 0.5, -np.inf), ub=(1.0, 0.5, 2.0), u_target=(0.0, 0.5, 1.0), x=(3.0, -2.0),
                     lam=(1e3, -1e3)),
    bad_index=1, bad_value=np.nan,
)
def test_controller_input_is_inside_the_bounds_and_solves_the_box_qp(case, bad_index, bad_value):
    problem, g_numeric = control_problem(case)
    lb, ub, R = problem.u_min, problem.u_max, problem.R
    x, lam = np.array(case.x), np.array(case.lam)
    q = g_numeric(x).T @ lam - R @ problem.u_target  # the QP's linear term, computed here
    tol = 1e-6 * max(1.0, float(np.abs(q).max()))
    clip_exact = problem.R_is_diagonal or not problem.is_bounded
    bad = x.copy()
    bad[bad_index % case.nx] = bad_value
    for qp in BACKENDS:
        if qp == "clip" and not clip_exact:
            with pytest.raises(ot.UnsupportedProblemError, match=r'^qp="clip": .*non-diagonal R'):
                CoNNController(lambda _x: lam, problem, qp=qp)
            continue
        controller = CoNNController(lambda _x: lam, problem, qp=qp)
        u = controller(x)
        assert u.shape == (case.nu,) and np.isfinite(u).all(), (qp, u)
        assert np.all(u >= lb) and np.all(u <= ub), (qp, u, lb, ub)  # exactly, no tolerance
        assert kkt_residual(R, q, lb, ub, u) <= tol, (qp, u, kkt_residual(R, q, lb, ub, u), tol)
        with pytest.raises(ValueError, match=r"^x: the state contains NaN or inf"):
            controller(bad)
        with pytest.raises(ValueError, match=r"^X: row 1 contains NaN or inf"):
            controller.batch(np.vstack([x, bad]))


# ================================================================ declaration fuzzing
#: A declaration error names its argument first ("Q: ...", "u_min, u_max: ...").
ARGUMENT = re.compile(r"^(x and u|x_target, u_target|u_min, u_max|T, dt|x|u|xdot|Q|R|u_min|u_max|x_target|u_target|T|dt|name): ")


@dataclass
class Declaration:
    """Positional and keyword arguments of one ControlAffineProblem call, and what it must give."""

    x: object
    u: object
    xdot: object
    kwargs: dict = field(default_factory=dict)
    unknown_field: bool = False
    expect: tuple | None = None  # (exception class or "builds", message pattern) for regressions


_X_ATOMS = {
    "id": lambda v: v, "sin": ca.sin, "sq": lambda v: v**2, "cube": lambda v: v**3, "inv": lambda v: 1 / v,
    "sqrt": ca.sqrt, "exp": ca.exp, "log": ca.log, "tanh": ca.tanh, "fabs": ca.fabs, "floor": ca.floor,
    "sign": ca.sign, "if_else": lambda v: ca.if_else(v > 0, v, -2 * v),
}
_NON_AFFINE = {
    "u^2": lambda uj, uk, xk: uj**2, "sin(u)": lambda uj, uk, xk: ca.sin(uj), "exp(u)": lambda uj, uk, xk: ca.exp(uj),
    "|u|": lambda uj, uk, xk: ca.fabs(uj), "floor(u)": lambda uj, uk, xk: ca.floor(uj),
    "sign(u)": lambda uj, uk, xk: ca.sign(uj), "u>0": lambda uj, uk, xk: uj > 0,
    "max(u,0)": lambda uj, uk, xk: ca.fmax(uj, 0), "fmod(u,1)": lambda uj, uk, xk: ca.fmod(uj, 1.0),
    "if_else(u>0,x,-x)": lambda uj, uk, xk: ca.if_else(uj > 0, xk, -xk), "u*u'": lambda uj, uk, xk: uj * uk,
    "x^u": lambda uj, uk, xk: xk**uj, "1/(1+u^2)": lambda uj, uk, xk: 1 / (1 + uj**2),
    "copysign(x,u)": lambda uj, uk, xk: ca.copysign(xk, uj), "sqrt(u)": lambda uj, uk, xk: ca.sqrt(uj),
}
_HOSTILE_NUMBERS = [0.0, 1e300, -1e300, 1e-300, 5e-324, np.nan, np.inf, -np.inf]


def chance(draw, k: int, n: int) -> bool:
    """True with probability about k / n (or less). Hypothesis favours small numbers and the
    ends of a range, so those mean False: the common, valid path."""
    return n // 2 <= draw(st.integers(0, n - 1)) < n // 2 + k


@st.composite
def coefficients(draw):
    if chance(draw, 1, 8):
        return draw(st.sampled_from(_HOSTILE_NUMBERS))
    return draw(st.floats(-3, 3))


@st.composite
def expressions(draw, x, u):
    """One state equation: drift, input terms (maybe with a g(x)), maybe non-affine or free-symbol terms."""
    nx, nu = x.shape[0], u.shape[0]
    row = ca.SX(0)
    for _ in range(draw(st.integers(0, 3))):
        atom = _X_ATOMS[draw(st.sampled_from(sorted(_X_ATOMS)))]
        row += draw(coefficients()) * atom(x[draw(st.integers(0, nx - 1))])
    for j in range(nu):
        if not chance(draw, 3, 10):
            gain = ca.SX(1) if draw(st.booleans()) else _X_ATOMS[draw(st.sampled_from(sorted(_X_ATOMS)))](x[draw(st.integers(0, nx - 1))])
            row += draw(coefficients()) * gain * u[j]
    if chance(draw, 1, 8):
        term = _NON_AFFINE[draw(st.sampled_from(sorted(_NON_AFFINE)))]
        j = draw(st.integers(0, nu - 1))
        row += draw(coefficients()) * term(u[j], u[(j + 1) % nu], x[draw(st.integers(0, nx - 1))])
    if chance(draw, 1, 30):
        row += ca.SX.sym("p")
    if chance(draw, 1, 10):
        row += draw(coefficients())
    return row


def _kind(draw, valid: str, *others: str, weight: int = 6) -> str:
    """``valid`` with probability about 1 - 1 / weight, else one of ``others``."""
    return draw(st.sampled_from(others)) if chance(draw, 1, weight) else valid


@st.composite
def symbol_args(draw, sym, arg, other):
    n = sym.shape[0]
    kind = _kind(draw, "ok", "mx", "list", "matrix", "expression", "repeated", "sparse", "empty", "ndarray", "shared",
                 weight=10)
    return {
        "ok": sym, "mx": ca.MX.sym(arg, n), "list": [sym[i] for i in range(n)], "matrix": ca.SX.sym(arg, n, 2),
        "expression": 2 * sym, "repeated": ca.vertcat(sym[0], sym[0]) if n == 1 else ca.vertcat(sym[0], sym[:-1]),
        "sparse": ca.SX(n, 1), "empty": ca.SX.sym(arg, 0), "ndarray": np.zeros(n), "shared": other[0],
    }[kind]


@st.composite
def dynamics_args(draw, x, u):
    nx = x.shape[0]
    rows = [draw(expressions(x, u)) for _ in range(nx)]
    kind = _kind(draw, "sx", "list", "tuple", "objarray", "floats", "dm", "mx", "str", "none", "short", "long",
                 "row", "zero", "mixed", weight=5)
    if kind == "sx":
        return ca.vertcat(*rows)
    if kind == "list":
        return rows
    if kind == "tuple":
        return tuple(rows)
    if kind == "objarray":
        arr = np.empty(nx, dtype=object)
        arr[:] = rows
        return arr
    numbers = draw(st.lists(coefficients(), min_size=nx, max_size=nx))
    return {
        "floats": np.array(numbers), "dm": ca.DM(numbers), "mx": ca.MX.sym("f", nx), "str": "x + u", "none": None,
        "short": ca.vertcat(*rows[:-1]) if nx > 1 else ca.SX(0, 1), "long": ca.vertcat(*rows, x[0]),
        "row": ca.vertcat(*rows).T, "zero": 0, "mixed": rows[:-1] + [ca.MX.sym("m")],
    }[kind]


@st.composite
def weight_args(draw, n, definite):
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    kind = _kind(draw, "ok", "scalar", "shape", "vector", "nan", "inf", "negative", "asymmetric", "huge",
                 "huge_asymmetric", "tiny", "ill", "str", "none", "symbol", "sx_constant", "dm", "lists", "ragged",
                 "complex", "zero", "boolean", "three_d", weight=4)
    base = np.diag(rng.uniform(0.1 if definite else 0.0, 3.0, n))
    if n > 1 and rng.random() < 0.5:
        B = rng.normal(size=(n, n))
        base = B @ B.T + (0.1 if definite else 0.0) * np.eye(n)
    asym = base.copy()
    asym[0, -1] += 1.0
    return {
        "ok": base, "scalar": 1.5, "shape": np.eye(n + 1), "vector": np.ones(n),
        "nan": np.where(np.eye(n) > 0, np.nan, 0.0), "inf": np.diag([np.inf] * n), "negative": -np.eye(n),
        "asymmetric": asym if n > 1 else np.array([[1.0, 2.0]]), "huge": 1e308 * np.eye(n),
        "huge_asymmetric": 1e308 * (np.eye(n) + np.eye(n, k=1) - np.eye(n, k=-1)),
        "tiny": 1e-300 * np.eye(n), "ill": np.diag(np.logspace(0, -11, n)), "str": "eye", "none": None,
        "symbol": ca.SX.sym("w", n, n), "sx_constant": ca.SX(base), "dm": ca.DM(base), "lists": base.tolist(),
        "ragged": [[1.0] * n, [1.0] * (n + 1)], "complex": base + 1j, "zero": np.zeros((n, n)), "boolean": True,
        "three_d": np.ones((n, n, 1)),
    }[kind]


@st.composite
def bound_args(draw, nu):
    kind = _kind(draw, "none", "symmetric", "vector", "one_sided", "wrong_length", "nan", "posinf_lower",
                 "neginf_upper", "crossed", "excludes_target", "str", "point", weight=3)
    b = draw(st.floats(0.1, 10))
    return {
        "none": {}, "symmetric": {"u_min": -b, "u_max": b}, "vector": {"u_min": [-b] * nu, "u_max": [b] * nu},
        "one_sided": {"u_max": b}, "wrong_length": {"u_min": [-b] * (nu + 1)}, "nan": {"u_min": [np.nan] * nu},
        "posinf_lower": {"u_min": np.inf}, "neginf_upper": {"u_max": -np.inf}, "crossed": {"u_min": b, "u_max": -b},
        "excludes_target": {"u_min": 1.0, "u_max": 2.0}, "str": {"u_max": "big"}, "point": {"u_min": 0.0, "u_max": 0.0},
    }[kind]


@st.composite
def target_args(draw, arg, n):
    kind = _kind(draw, "default", "zeros", "random", "wrong_length", "nan", "inf", "str", "huge", weight=5)
    values = draw(st.lists(st.floats(-3, 3), min_size=n, max_size=n))
    return {
        "default": {}, "zeros": {arg: np.zeros(n)}, "random": {arg: values}, "wrong_length": {arg: [0.0] * (n + 1)},
        "nan": {arg: [np.nan] * n}, "inf": {arg: [np.inf] * n}, "str": {arg: "origin"}, "huge": {arg: [1e308] * n},
    }[kind]


_GRIDS = [(10.0, 0.05), (1, 0.1), (0.0, 0.1), (-1.0, 0.1), (np.nan, 0.1), (np.inf, 0.1), (1e308, 1e-10), (10.0, 5e-324),
          ("10", 0.1), (True, 0.1), (10.0, 0.03), (np.float64(2.0), np.int64(1)), (1e-300, 1e-300), (1.0, np.inf),
          (None, 0.1), (1e200, 1.0)]


@st.composite
def declarations(draw):
    nx, nu = draw(st.integers(1, 3)), draw(st.integers(1, 3))
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    kwargs = {"Q": draw(weight_args(nx, definite=False)), "R": draw(weight_args(nu, definite=True))}
    kwargs.update(draw(bound_args(nu)))
    kwargs.update(draw(target_args("x_target", nx)))
    kwargs.update(draw(target_args("u_target", nu)))
    if chance(draw, 1, 5):
        kwargs["T"], kwargs["dt"] = draw(st.sampled_from(_GRIDS))
    if chance(draw, 1, 10):
        kwargs["name"] = draw(st.sampled_from(["", "   ", 3, None, "ok name"]))
    unknown = chance(draw, 1, 30)
    if unknown:
        kwargs[draw(st.sampled_from(["horizon", "umax", "Qf"]))] = 1.0
    return Declaration(
        x=draw(symbol_args(x, "x", u)), u=draw(symbol_args(u, "u", x)), xdot=draw(dynamics_args(x, u)),
        kwargs=kwargs, unknown_field=unknown,
    )


def _regressions():
    """Declarations that crashed (or built wrongly) before the fixes in octoolbox/problem.py."""
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    x2 = ca.SX.sym("x", 2)
    objects = np.empty(2, dtype=object)
    objects[:] = [x2[1], -x2[0] + u]
    PDE = ot.ProblemDefinitionError
    return [
        # OverflowError from round(T / dt)
        Declaration(x, u, -x + u, dict(Q=1.0, R=1.0, T=1e308, dt=1e-10), expect=(PDE, r"^T, dt: T / dt overflows")),
        # NotImplementedError from casadi.vertcat
        Declaration(x, u, ["x + u"], dict(Q=1.0, R=1.0), expect=(PDE, r"^xdot: cannot stack .*\['str'\]")),
        Declaration(x2, u, [x2[0], ca.MX.sym("m")], dict(Q=np.eye(2), R=1.0), expect=(PDE, r"^xdot: cannot stack .*\['MX', 'SX'\]")),
        # CasADi RuntimeError "Duplicate expression" building a Function
        Declaration(ca.vertcat(x, x), u, ca.vertcat(x, u), dict(Q=np.eye(2), R=1.0),
                    expect=(PDE, r"^x: every entry must be a distinct free symbol")),
        # a structurally sparse x was accepted as two states without symbols
        Declaration(ca.SX(2, 1), u, ca.vertcat(u, u), dict(Q=np.eye(2), R=1.0),
                    expect=(PDE, r"^x: every entry must be a distinct free symbol")),
        # piecewise-constant in u: d/du = 0, so the jacobian test accepted them as affine (g = 0)
        Declaration(x, u, -x + ca.floor(u), dict(Q=1.0, R=1.0), expect=(ot.NotAffineError, r"^xdot: state equation 0 .*piecewise-constant")),
        Declaration(x, u, -x + u + (u > 1), dict(Q=1.0, R=1.0), expect=(ot.NotAffineError, r"piecewise-constant")),
        Declaration(x, u, -x + ca.if_else(u > 0, x, -x) + u, dict(Q=1.0, R=1.0), expect=(ot.NotAffineError, r"piecewise-constant")),
        # ...but a switch on x only is fine: g(x) = 1 or 2
        Declaration(x, u, -x + ca.if_else(x > 0, u, 2 * u), dict(Q=1.0, R=1.0), expect=("builds", "")),
        # an object array of expressions was turned into NaN ("xdot evaluates to [nan nan]")
        Declaration(x2, u, objects, dict(Q=np.eye(2), R=1.0), expect=("builds", "")),
        # symbols and None in numeric arguments were turned into NaN ("Q: contains NaN")
        Declaration(x, u, -x + u, dict(Q=ca.SX.sym("q"), R=1.0), expect=(PDE, r"^Q: expected numbers of shape \(1, 1\), got the symbolic")),
        Declaration(x, u, -x + u, dict(Q=1.0, R=[[x]]), expect=(PDE, r"^R: expected numbers .*symbolic")),
        Declaration(x, u, -x + u, dict(Q=None, R=1.0), expect=(PDE, r"^Q: expected an array of numbers of shape \(1, 1\), got None")),
        # an overflow RuntimeWarning in the symmetry check
        Declaration(x2, u, ca.vertcat(x2[1], u - x2[0]), dict(Q=[[1e308, -1e308], [1e308, 1e308]], R=1.0),
                    expect=(ot.NotSymmetricError, r"^Q: expected a symmetric matrix, got max \|Q - Q'\| = inf")),
        # a ComplexWarning, and the imaginary part silently dropped
        Declaration(x, u, -x + u, dict(Q=1.0, R=np.array([[2.0 + 1j]])), expect=(PDE, r"^R: expected real numbers .*got complex")),
        # an input that enters no equation: deriving the PMP conditions raised a CasADi
        # RuntimeError ("Sparsities of v and vdef must match") in octoolbox/pmp.py
        Declaration(x2, u, np.zeros(2), dict(Q=np.eye(2), R=1.0), expect=("builds", "")),
        Declaration(x2, ca.SX.sym("u", 2), ca.vertcat(x2[1], -x2[0]), dict(Q=np.eye(2), R=np.eye(2), u_max=1.0), expect=("builds", "")),
        # the index was printed as (np.int64(0),)
        Declaration(x, u, -x + u, dict(Q=1.0, R=1.0, u_min=[np.nan]), expect=(ot.NonFiniteError, r"^u_min: contains NaN at index \(0,\); ")),
    ]


def _check_split(problem):
    """The problem's f(x) + g(x) u reproduces its xdot at points around the target."""
    rng = np.random.default_rng(0)
    xdot = ca.Function("xdot", [problem.x, problem.u], [problem.xdot])
    pmp = problem.pmp
    for scale in (0.0, 0.5, 2.0):
        xv = problem.x_target + scale * rng.normal(size=problem.nx)
        uv = problem.u_target + np.resize([1.7, -2.3, 0.6], problem.nu) * max(scale, 1.0)
        with np.errstate(all="ignore"):
            want = np.asarray(xdot(xv, uv), dtype=float).ravel()
            f = np.asarray(pmp.f(xv), dtype=float).ravel()
            g = np.asarray(pmp.g(xv), dtype=float).reshape(problem.nx, problem.nu)
            got = f + g @ uv
            scale = 1.0 + np.abs(f) + np.abs(g) @ np.abs(uv)  # rounding is relative to the terms, not their sum
            error = np.abs(got - want)
        ok = np.isfinite(want) & np.isfinite(got) & np.isfinite(scale)
        assert np.all(error[ok] <= 1e-9 * scale[ok]), (xv, uv, got, want)


def _outcome(decl):
    try:
        problem = ControlAffineProblem(decl.x, decl.u, decl.xdot, **decl.kwargs)
    except ot.ProblemDefinitionError as exc:
        message = str(exc)
        assert ARGUMENT.match(message), f"the message does not start with the argument it names: {message!r}"
        return exc
    except TypeError as exc:
        assert decl.unknown_field and "unexpected keyword argument" in str(exc), repr(exc)
        return exc
    assert not decl.unknown_field
    assert isinstance(problem.pmp, ot.PMPConditions)
    assert len(problem.fingerprint) == 64 and repr(problem).startswith("ControlAffineProblem(")
    _check_split(problem)
    return problem


def regression_examples(test):
    """``@example(decl=...)`` for every entry of :func:`_regressions`."""
    for decl in reversed(_regressions()):
        test = example(decl=decl)(test)
    return test


@HOSTILE
@given(decl=declarations())
@regression_examples
def test_any_declaration_builds_a_valid_problem_or_raises_a_declaration_error(decl):
    outcome = _outcome(decl)
    event(f"outcome: {type(outcome).__name__}")
    if decl.expect is not None:
        kind, pattern = decl.expect
        if kind == "builds":
            assert isinstance(outcome, ControlAffineProblem), repr(outcome)
        else:
            assert isinstance(outcome, kind) and re.search(pattern, str(outcome)), repr(outcome)


# ====================================================================== command line
def _one_error_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, stderr
    assert lines[0].startswith("octoolbox: error: ")
    return lines[0]


CLI_CASES = {
    "simulate, missing model": (["simulate", "paper_1d", "--model", "missing.pt"], r"model file 'missing.pt' does not exist"),
    "export, missing model": (["export", "missing.pt", "--problem", "paper_1d", "--to", "casadi", "--out", "o"],
                              r"model file 'missing.pt' does not exist"),
    "simulate, corrupted model": (["simulate", "paper_1d", "--model", "garbage.pt"], r"model file 'garbage.pt' is truncated or corrupted"),
    "export, corrupted model": (["export", "garbage.pt", "--problem", "paper_1d", "--to", "casadi", "--out", "o"],
                                r"model file 'garbage.pt' is truncated or corrupted"),
    "simulate, damaged model": (["simulate", "paper_1d", "--model", "damaged.pt"],
                                r"model file 'damaged.pt' is damaged: its entries do not fit together"),
    "simulate, model of another problem": (["simulate", "vanderpol", "--model", "m.pt"],
                                           r"model file 'm.pt' was trained for problem 'paper_1d'.*not for 'vanderpol'"),
    "simulate, wrong problem name": (["simulate", "paper1d", "--model", "m.pt"], r"no problem named 'paper1d' in the library"),
    "export, wrong problem name": (["export", "m.pt", "--problem", "paper1d", "--to", "casadi", "--out", "o"],
                                   r"no problem named 'paper1d' in the library"),
    "simulate, --x0 1,abc": (["simulate", "paper_1d", "--model", "m.pt", "--x0", "1,abc"], r"argument --x0: expected numbers separated by commas, got '1,abc'"),
    "simulate, --x0 nan": (["simulate", "paper_1d", "--model", "m.pt", "--x0", "nan"], r"argument --x0: expected finite numbers"),
    "simulate, wrong x0 length": (["simulate", "paper_1d", "--model", "m.pt", "--x0", "1,2"],
                                  r"x0: expected shape \(1,\) for problem 'paper_1d', got \(2,\)"),
    "simulate, --u-max nan": (["simulate", "paper_1d", "--model", "m.pt", "--u-max", "nan"], r"u_min: contains NaN at index \(0,\)"),
    "simulate, --T 0.33": (["simulate", "paper_1d", "--model", "m.pt", "--T", "0.33"], r"T, dt: T / dt must be a positive integer"),
    "export into a file": (["export", "m.pt", "--problem", "paper_1d", "--to", "casadi", "--out", "m.pt"],
                           r"out_dir: 'm.pt' is a file, expected a folder"),
    "train, missing dataset": (["train", "missing.npz", "--out", "x.pt"], r"dataset file 'missing.npz' does not exist"),
    "train, corrupted dataset": (["train", "garbage.npz", "--out", "x.pt"], r"dataset file 'garbage.npz' is truncated or corrupted"),
    "dataset, wrong --low length": (["dataset", "paper_1d", "--out", "d.npz", "--low", "0,1,2", "--high", "3"],
                                    r"--low: expected 1 number for problem 'paper_1d', got 3"),
    "dataset, checkpoint is a file": (["dataset", "paper_1d", "--out", "d.npz", "--low", "0", "--high", "1", "--num", "2",
                                       "--checkpoint", "m.pt", "--no-progress"], r"checkpoint 'm.pt' is a file, expected a folder"),
    "compare, not a Python file": (["compare", "./broken.py"], r"problem: file '(\./)?broken.py' is not valid Python \(.*, line 1\); give a .py file"),
}


def _tiny_model(problem):
    """An untrained CoNN for ``problem`` (LQR gains): enough for the CLI to load and run it."""
    P = ot.lqr(problem).P
    return ot.CoNN(problem.nx, 3, dt=problem.dt, x_target=problem.x_target, P_lqr=np.stack([P] * 3),
                   x_mean=np.zeros(problem.nx), x_std=np.ones(problem.nx), out_scale=1.0, hidden=(4,),
                   problem_name=problem.name, fingerprint=problem.unbounded_fingerprint)


@pytest.fixture(scope="module")
def cli_runs(tmp_path_factory):
    """Every CLI case run once in its own process (concurrently: each pays the torch import)."""
    import torch

    folder = tmp_path_factory.mktemp("cli")
    _tiny_model(ot.load_problem("paper_1d")).save(folder / "m.pt")
    payload = torch.load(folder / "m.pt", weights_only=True)
    payload["config"]["nx"] = 2  # right format, entries that do not fit together
    torch.save(payload, folder / "damaged.pt")
    (folder / "garbage.pt").write_bytes(b"\x80\x04 this is no model")
    (folder / "garbage.npz").write_bytes(b"PK\x03\x04 this is no dataset")
    (folder / "broken.py").write_text("def make_problem(:\n")
    env = {**os.environ, "MPLBACKEND": "Agg"}

    def run(args):
        return subprocess.run([sys.executable, "-m", "octoolbox.cli", *args], capture_output=True, text=True,
                              timeout=240, cwd=folder, env=env)

    with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:
        results = dict(zip(CLI_CASES, pool.map(run, [args for args, _ in CLI_CASES.values()])))
    return folder, results


@pytest.mark.parametrize("case", list(CLI_CASES))
def test_cli_hostile_input_exits_2_with_one_line_and_no_traceback(cli_runs, case):
    _, results = cli_runs
    proc = results[case]
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    line = _one_error_line(proc.stderr)
    assert re.search(CLI_CASES[case][1], line), line
    assert proc.stdout == ""


def test_cli_export_into_a_file_leaves_the_file_alone(cli_runs):
    folder, _ = cli_runs
    ot.CoNN.load(folder / "m.pt", ot.load_problem("paper_1d"))  # still the model it was


# ============================================================ artifact error messages
# Truncated files, other format versions and other problems are checked in test_data.py and
# test_network.py; these are the damaged-file paths they do not reach.
def test_model_files_that_are_no_octoolbox_model_or_damaged(tmp_path):
    import torch

    paper = ot.load_problem("paper_1d")
    path = _tiny_model(paper).save(tmp_path / "m.pt")
    (tmp_path / "garbage.pt").write_bytes(b"\x80\x04 this is no model")
    with pytest.raises(ot.ArtifactError, match=r"model file '.*garbage.pt' is truncated or corrupted"):
        ot.CoNN.load(tmp_path / "garbage.pt")
    torch.save({"weights": [1.0]}, tmp_path / "other.pt")
    with pytest.raises(ot.ArtifactError, match=r"model file '.*other.pt' is not an octoolbox CoNN file \(format None\)"):
        ot.CoNN.load(tmp_path / "other.pt")
    payload = torch.load(path, weights_only=True)
    torch.save({k: payload[k] for k in ("format", "format_version")}, tmp_path / "empty.pt")
    with pytest.raises(ot.ArtifactError, match=r"model file '.*empty.pt' is damaged: it lacks the entry 'config'"):
        ot.CoNN.load(tmp_path / "empty.pt", paper)
    del payload["state_dict"]["mlp.0.weight"]
    torch.save(payload, tmp_path / "partial.pt")
    with pytest.raises(ot.ArtifactError, match=r"model file '.*partial.pt' is damaged: .*Missing key\(s\) .*mlp.0.weight"):
        ot.CoNN.load(tmp_path / "partial.pt", paper)


def test_dataset_files_that_are_no_octoolbox_dataset(tmp_path):
    np.save(tmp_path / "array.npy", np.zeros(3))
    with pytest.raises(ot.DatasetError, match=r"dataset file '.*array.npy' is a single numpy array, not an octoolbox dataset"):
        ot.CostateDataset.load(tmp_path / "array.npy")
    np.savez(tmp_path / "foreign.npz", metadata=np.array('{"format": "someone.else"}'))
    with pytest.raises(ot.DatasetError, match=r"dataset file '.*foreign.npz' is not an octoolbox dataset \(format 'someone.else'\)"):
        ot.CostateDataset.load(tmp_path / "foreign.npz")


def test_checkpoint_folders_that_cannot_be_resumed(tmp_path):
    paper = ot.load_problem("paper_1d")

    def start(folder):
        return ot.generate_dataset(paper, [[1.0]], workers=1, progress=False, checkpoint=folder)

    (tmp_path / "file").write_text("x")
    with pytest.raises(ot.DatasetError, match=r"checkpoint '.*file' is a file, expected a folder"):
        start(tmp_path / "file")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "checkpoint.json").write_text("{not json")
    with pytest.raises(ot.DatasetError, match=r"checkpoint '.*broken': checkpoint.json is unreadable"):
        start(broken)
    future = tmp_path / "future"
    future.mkdir()
    (future / "checkpoint.json").write_text('{"format": "octoolbox.DatasetCheckpoint", "format_version": 99, "key": {}}')
    with pytest.raises(ot.DatasetError, match=r"checkpoint '.*future' has format 'octoolbox.DatasetCheckpoint' version 99, expected"):
        start(future)


def test_problem_file_that_is_not_python(tmp_path):
    path = tmp_path / "broken.py"
    path.write_text("def make_problem(:\n")
    with pytest.raises(ot.ProblemNotFoundError, match=r"problem: file '.*broken.py' is not valid Python"):
        ot.load_problem(path)


# ================================================================= counts
def test_is_integer_takes_python_and_numpy_integers_only():
    from octoolbox.validation import is_integer

    assert all(is_integer(v) for v in (0, 3, -2, np.int64(3), np.uint8(1)))
    assert not any(is_integer(v) for v in (True, False, np.bool_(True), 3.0, np.float64(3.0), "3", None, [3]))


def test_count_arguments_refuse_a_bool_with_the_argument_named():
    """``True`` is an ``int`` to Python; every count argument refuses it, with its name."""
    from octoolbox.data.windows import split_trajectories
    from octoolbox.sampled_pmp import sampled_conditions

    problem = ot.load_problem("paper_1d")
    data = ot.generate_dataset(problem, [[-1.0], [1.0]], workers=1, progress=False)
    cases = [
        ("num", lambda: ot.box_random([-1.0], [1.0], True)),
        ("seed", lambda: ot.box_random([-1.0], [1.0], 3, seed=True)),
        ("n", lambda: ot.sliding_windows(data, True)),
        ("data", lambda: split_trajectories(True)),
        ("batch_size", lambda: ot.train_conn(data, batch_size=True, progress=False)),
        ("bins", lambda: data.by_distance(bins=True)),
        ("newton", lambda: sampled_conditions(problem, newton=True)),
        ("aggregate", lambda: ot.Variant("v", 0.0, "V", aggregate=True)),
    ]
    for arg, call in cases:
        with pytest.raises((TypeError, ValueError), match=rf"^{arg}\b|'v': {arg}\b"):
            call()
