"""octoolbox.solvers.fast_eval against the plain CasADi call ``np.asarray(f(*args), dtype=float)``,
and the solve_bvp callbacks of octoolbox.solvers.canonical on it against the same callbacks on the
plain call (``ColumnFunction.enabled = False``): the same arrays to 1e-14 (in fact bit for bit) and
the same memory layout, on several problems, constrained and not, the box-QP law included, and
several mesh sizes in an order that meets new sizes after others."""

from __future__ import annotations

import gc
import sys
import threading
import weakref

import casadi as ca
import numpy as np
import pytest

import octoolbox as ot
from octoolbox.solvers.canonical import BoxQPSystem, canonical_system
from octoolbox.solvers.fast_eval import MAX_CHUNK, ColumnFunction, _chunks, column_function

CASES = [("attitude", {}), ("attitude", {"constrained": True}), ("cartpole", {"constrained": True}),
         ("vanderpol", {}), ("vanderpol", {"constrained": True}), ("oscillator_2u", {})]
# m = 1, a mesh size met for the first time after others (5), one over MAX_CHUNK, 601 twice
SIZES = (601, 1, 337, 2, 5, 601, MAX_CHUNK + 3)
EPS = 1e-3


def plain(f, args, outputs=None):
    res = f(*args)
    res = [res] if f.n_out() == 1 else res
    return [np.asarray(res[i], dtype=float) for i in (range(f.n_out()) if outputs is None else outputs)]


def listed(out):
    return list(out) if isinstance(out, tuple) else [out]


def layout(a):
    """The strides of the axes longer than 1 (the others' strides mean nothing)."""
    return [s for s, n in zip(a.strides, a.shape) if n > 1]


def assert_same(got, want):
    assert type(got) is type(want)
    for g, w in zip(listed(got), listed(want), strict=True):
        assert g.shape == w.shape and g.dtype == w.dtype
        assert g.flags.c_contiguous == w.flags.c_contiguous and layout(g) == layout(w)
        np.testing.assert_allclose(g, w, rtol=1e-14, atol=0)


def states(problem, m, seed):
    rng = np.random.default_rng(seed)
    x = np.asarray(problem.x_target, dtype=float)[:, None] + 0.3 * rng.standard_normal((problem.nx, m))
    return np.vstack([x, 0.5 * rng.standard_normal((problem.nx, m))])


def test_chunks_are_powers_of_two_that_add_up():
    for m in [*range(0, 3000, 37), MAX_CHUNK, 2 * MAX_CHUNK + 1]:
        chunks = _chunks(m)
        assert sum(chunks) == m
        assert all(k & (k - 1) == 0 and 0 < k <= MAX_CHUNK for k in chunks)
        assert chunks == sorted(chunks, reverse=True)


@pytest.mark.parametrize("name, kw", CASES)
def test_pmp_functions_equal_the_plain_call(name, kw):
    problem = ot.load_problem(name, **kw)
    pmp, nx, nu = problem.pmp, problem.nx, problem.nu
    calls = [  # (function, outputs, arguments of y, u)
        (pmp.ode, None, lambda y, u: (y,)), (pmp.ode_jac, None, lambda y, u: (y,)),
        (pmp.cost_rate, None, lambda y, u: (y,)), (pmp.u_unconstrained, None, lambda y, u: (y[:nx], y[nx:])),
        (pmp.ode_smooth, None, lambda y, u: (y, EPS)), (pmp.ode_smooth_jac, None, lambda y, u: (y, EPS)),
        (pmp.cost_rate_smooth, None, lambda y, u: (y, EPS)), (pmp.u_smooth, None, lambda y, u: (y[:nx], y[nx:], EPS)),
        (pmp.box_residual, None, lambda y, u: (y, u, EPS)), (pmp.box_residual, (1,), lambda y, u: (y, u, EPS)),
        (pmp.box_residual, (2, 1), lambda y, u: (y, u, EPS)), (pmp.box_F, None, lambda y, u: (y, u, EPS)),
        (pmp.ode_u, None, lambda y, u: (y, u)), (pmp.ode_u, (0,), lambda y, u: (y, u)),
        (pmp.rate_u, None, lambda y, u: (y, u)),
    ]
    fast = [ColumnFunction(f, outputs) for f, outputs, _ in calls]
    for seed, m in enumerate(SIZES):
        y = states(problem, m, seed)
        u = np.random.default_rng(seed).standard_normal((nu, m))
        for cf, (f, outputs, args) in zip(fast, calls):
            want = plain(f, args(y, u), outputs)
            assert_same(cf(*args(y, u)), want[0] if len(want) == 1 else tuple(want))


@pytest.mark.parametrize("name, kw", CASES)
def test_callbacks_equal_the_plain_path(name, kw, monkeypatch):
    problem = ot.load_problem(name, **kw)
    for eps in (None, EPS) if problem.is_bounded else (None,):
        fast = canonical_system(problem, eps)
        with monkeypatch.context() as mp:
            mp.setattr(ColumnFunction, "enabled", False)
            slow = canonical_system(problem, eps)
        assert type(fast) is type(slow)
        for seed, m in enumerate(SIZES):
            y = states(problem, m, seed)
            got = [fast.fun(0.0, y), fast.fun_jac(0.0, y), fast.rate(y), fast.u(y)]
            with monkeypatch.context() as mp:
                mp.setattr(ColumnFunction, "enabled", False)
                want = [slow.fun(0.0, y), slow.fun_jac(0.0, y), slow.rate(y), slow.u(y)]
            for g, w in zip(got, want):
                assert_same(g, w)


def test_the_box_qp_law_is_among_the_cases():
    assert any(isinstance(canonical_system(ot.load_problem(n, **kw), EPS), BoxQPSystem)
               for n, kw in CASES if ot.load_problem(n, **kw).is_bounded)


@pytest.mark.parametrize("name, kw, x0", [("attitude", {}, [0.1, 0.1, 0.1, 0.05, 0.0, 0.0]),
                                          ("vanderpol", {"constrained": True}, [1.0, -0.5])])
def test_a_whole_solve_is_bit_for_bit_the_plain_one(name, kw, x0, monkeypatch):
    problem = ot.load_problem(name, **kw)
    fast = ot.solve_indirect(problem, x0)
    monkeypatch.setattr(ColumnFunction, "enabled", False)
    slow = ot.solve_indirect(problem, x0)
    assert fast.success and slow.success
    for field in ("t", "x", "u", "lam"):
        assert np.array_equal(getattr(fast, field), getattr(slow, field))
    assert fast.cost == slow.cost and fast.niter == slow.niter


def test_shared_columns_1d_arguments_and_odd_shapes_behave_like_the_plain_call():
    problem = ot.load_problem("attitude", constrained=True)
    pmp = problem.pmp
    y = states(problem, 7, 0)
    u = np.array([[0.1], [-0.2], [0.3]])
    assert_same(ColumnFunction(pmp.box_F)(y, u, EPS), plain(pmp.box_F, (y, u, EPS))[0])  # u shared
    assert_same(ColumnFunction(pmp.box_F)(y, u[:, 0], np.array([EPS])), plain(pmp.box_F, (y, u[:, 0], EPS))[0])
    assert_same(ColumnFunction(pmp.ode)(y[:, 0]), plain(pmp.ode, (y[:, 0],))[0])
    assert_same(ColumnFunction(pmp.ode)(np.asfortranarray(y)), plain(pmp.ode, (y,))[0])
    assert_same(ColumnFunction(pmp.ode)(y[:, ::2]), plain(pmp.ode, (y[:, ::2],))[0])
    assert_same(ColumnFunction(pmp.ode)(np.zeros((12, 0))), plain(pmp.ode, (np.zeros((12, 0)),))[0])
    for odd in [(y[:11],), (y, y), (), (ca.SX.sym("y", 12),)]:  # what the plain call does, result or error
        try:
            want = plain(pmp.ode, odd)[0]
        except Exception as exc:  # noqa: BLE001
            with pytest.raises(type(exc)):
                ColumnFunction(pmp.ode)(*odd)
        else:
            assert_same(ColumnFunction(pmp.ode)(*odd), want)
    with pytest.raises(RuntimeError):  # 7 columns against 6
        ColumnFunction(pmp.ode_u)(y, np.zeros((3, 6)))


def test_other_functions_mx_and_matrix_inputs():
    X = ca.MX.sym("X", 3)
    f = ca.Function("f", [X], [ca.sin(X) * X[0], ca.mtimes(X, X.T)])
    a = np.random.default_rng(1).standard_normal((3, 9))
    assert_same(ColumnFunction(f)(a), tuple(plain(f, (a,))))
    A = ca.SX.sym("A", 2, 2)
    g = ca.Function("g", [A], [ca.det(A)])  # a matrix input: the plain path
    assert_same(ColumnFunction(g)(np.eye(2)), plain(g, (np.eye(2),))[0])


def test_calls_from_threads_are_right():
    # the same chunks in every thread and frequent switches: without the lock, the buffers'
    # bindings race (wrong results or a corrupted heap)
    problem = ot.load_problem("attitude")
    f = ColumnFunction(problem.pmp.ode)
    ys = [states(problem, 37, seed) for seed in range(4)]
    wants = [plain(problem.pmp.ode, (y,))[0] for y in ys]
    errors = []

    def work(i):
        for _ in range(300):
            if not np.array_equal(f(ys[i]), wants[i]):
                errors.append(i)

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        threads = [threading.Thread(target=work, args=(i,)) for i in range(len(ys))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(interval)
    assert not errors


def test_column_function_is_cached_while_its_function_lives():
    x = ca.SX.sym("x", 2)
    f = ca.Function("f", [x], [x * 2, x.T @ x])
    assert column_function(f) is column_function(f)
    assert column_function(f, (1,)) is column_function(f, [1]) and column_function(f, (1,)) is not column_function(f)
    ref = weakref.ref(column_function(f))
    del f
    gc.collect()
    assert ref() is None
