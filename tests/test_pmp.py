"""The derived Pontryagin conditions against hand derivations and exact references.

References that cannot drift: the paper's own formulas for its 1-D problem (Sec. V),
u* = u_t - R^-1 g' lam from dH/du = 0, an exact box-QP solver by enumeration of active
sets (strictly convex, so the best stationary point over all faces is the global
minimiser), and central finite differences for the Jacobians.
"""

import itertools

import numpy as np
import pytest

import octoolbox as ot


def npy(value):
    return np.asarray(value, dtype=float)


def box_qp_exact(P, q, lb, ub):
    """argmin 1/2 u'Pu + q'u over lb <= u <= ub, P positive definite, by enumerating faces."""
    n = q.size
    best, best_val = None, np.inf
    for face in itertools.product(("free", "lo", "hi"), repeat=n):
        if any((s == "lo" and not np.isfinite(lb[i])) or (s == "hi" and not np.isfinite(ub[i])) for i, s in enumerate(face)):
            continue
        u = np.zeros(n)
        fixed = np.array([s != "free" for s in face])
        for i, s in enumerate(face):
            if s == "lo":
                u[i] = lb[i]
            elif s == "hi":
                u[i] = ub[i]
        free = ~fixed
        if free.any():
            rhs = -(q[free] + P[np.ix_(free, fixed)] @ u[fixed])
            u[free] = np.linalg.solve(P[np.ix_(free, free)], rhs)
        if np.any(u < lb - 1e-12) or np.any(u > ub + 1e-12):
            continue
        val = 0.5 * u @ P @ u + q @ u
        if val < best_val:
            best, best_val = u, val
    return best


def test_box_qp_reference_solver_is_itself_right():
    # unconstrained minimiser inside the box; then a case checked by hand
    P = np.array([[2.0, 0.5], [0.5, 1.0]])
    q = np.array([-1.0, 0.2])
    inside = box_qp_exact(P, q, np.full(2, -10.0), np.full(2, 10.0))
    np.testing.assert_allclose(inside, np.linalg.solve(P, -q), rtol=1e-14)
    # min (u1^2 + u2^2)/2 + u1 u2 * 0.9 ... with q = (-5, 0): u1 hits 1, then u2 = -0.9 * 1
    P = np.array([[1.0, 0.9], [0.9, 1.0]])
    u = box_qp_exact(P, np.array([-5.0, 0.0]), np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    np.testing.assert_allclose(u, [1.0, -0.9], rtol=1e-14)


# ----------------------------------------------------------------------------- paper_1d
def test_paper_1d_conditions_match_the_papers_formulas_at_random_points():
    pmp = ot.load_problem("paper_1d").pmp
    rng = np.random.default_rng(1)
    for x, u, lam in rng.uniform(-6, 6, size=(50, 3)):
        assert float(pmp.H(x, u, lam)) == pytest.approx(0.5 * x**2 + 0.5 * u**2 + lam * (-x**2 + x + u), rel=1e-13, abs=1e-12)
        assert float(pmp.lam_dot(x, u, lam)) == pytest.approx(-(x - 2 * lam * x + lam), rel=1e-13, abs=1e-12)
        assert float(pmp.u_unconstrained(x, lam)) == pytest.approx(-lam, rel=1e-15)
        assert float(pmp.L(x, u)) == pytest.approx(0.5 * (x**2 + u**2), rel=1e-15)
        ydot = npy(pmp.ode(np.array([x, lam]))).ravel()
        np.testing.assert_allclose(ydot, [-x**2 + x - lam, -(x - 2 * lam * x + lam)], rtol=1e-13, atol=1e-12)
        assert float(pmp.cost_rate(np.array([x, lam]))) == pytest.approx(0.5 * (x**2 + lam**2), rel=1e-14)


def test_paper_1d_saturated_law_is_the_papers_sat():
    pmp = ot.load_problem("paper_1d", constrained=True).pmp
    assert pmp.saturated_is_exact
    for lam in (-30.0, -20.2, -5.0, 0.0, 7.5, 20.1, 25.0):
        assert float(pmp.u_saturated(0.3, lam)) == float(np.clip(-lam, -20.1, 20.1))


def test_linearisation_at_the_target():
    vdp = ot.load_problem("vanderpol").pmp
    np.testing.assert_array_equal(vdp.A, [[0.0, 1.0], [-1.0, 2.0]])
    np.testing.assert_array_equal(vdp.B, [[0.0], [1.0]])


# ----------------------------------------------------------------------------- u* and QP data
@pytest.mark.parametrize("name", ["oscillator_2u", "attitude", "cartpole"])
def test_unconstrained_law_and_qp_data_with_non_trivial_R(name):
    problem = ot.load_problem(name)
    pmp = problem.pmp
    rng = np.random.default_rng(2)
    R_inv = np.linalg.inv(problem.R)
    for _ in range(20):
        x = rng.normal(size=problem.nx) * 0.5
        lam = rng.normal(size=problem.nx) * 3
        g = npy(pmp.g(x)).reshape(problem.nx, problem.nu)
        u_star = npy(pmp.u_unconstrained(x, lam)).ravel()
        np.testing.assert_allclose(u_star, problem.u_target - R_inv @ g.T @ lam, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(npy(pmp.qp_q(x, lam)).ravel(), g.T @ lam - problem.R @ problem.u_target, rtol=1e-12, atol=1e-12)
        # u* is the stationary point of H: dH/du = 0 there (checked by central differences)
        h = 1e-6
        grad = [(float(pmp.H(x, u_star + h * e, lam)) - float(pmp.H(x, u_star - h * e, lam))) / (2 * h) for e in np.eye(problem.nu)]
        np.testing.assert_allclose(grad, 0.0, atol=1e-6 * (1 + np.abs(lam).max()))


def test_unconstrained_law_and_qp_data_with_a_non_zero_target_input():
    # oscillator moved to x_t = (1, 0): A x_t + B u_t = 0 needs u_t = (0, 1)
    problem = ot.load_problem("oscillator_2u").replace(x_target=[1.0, 0.0], u_target=[0.0, 1.0])
    pmp = problem.pmp
    B = np.array([[1.0, 0.0], [0.5, 1.0]])
    rng = np.random.default_rng(3)
    for _ in range(10):
        x, lam = rng.normal(size=2), rng.normal(size=2)
        np.testing.assert_allclose(npy(pmp.u_unconstrained(x, lam)).ravel(), [0.0, 1.0] - np.linalg.solve(problem.R, B.T @ lam), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(npy(pmp.qp_q(x, lam)).ravel(), B.T @ lam - problem.R @ [0.0, 1.0], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", ["oscillator_2u", "attitude"])
def test_qp_objective_is_H_up_to_a_constant_in_u(name):
    problem = ot.load_problem(name).replace(x_target=None, u_target=None)
    pmp = problem.pmp
    rng = np.random.default_rng(4)
    x, lam = rng.normal(size=problem.nx) * 0.3, rng.normal(size=problem.nx)
    q = npy(pmp.qp_q(x, lam)).ravel()
    offsets = []
    for _ in range(10):
        u = rng.normal(size=problem.nu) * 2
        offsets.append(float(pmp.H(x, u, lam)) - (0.5 * u @ pmp.P @ u + q @ u))
    np.testing.assert_allclose(offsets, offsets[0], rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(pmp.P, problem.R)


# ----------------------------------------------------------------------------- box QP
def test_saturated_law_is_the_box_qp_minimiser_for_diagonal_R():
    problem = ot.load_problem("oscillator_2u").replace(R=np.diag([1.0, 2.0]), u_min=[-0.5, -1.0], u_max=[0.5, 0.2])
    pmp = problem.pmp
    assert pmp.saturated_is_exact
    rng = np.random.default_rng(5)
    saturated_somewhere = 0
    for _ in range(200):
        x, lam = rng.normal(size=2), rng.normal(size=2) * 2
        u_qp = box_qp_exact(pmp.P, npy(pmp.qp_q(x, lam)).ravel(), pmp.lb, pmp.ub)
        u_sat = npy(pmp.u_saturated(x, lam)).ravel()
        np.testing.assert_allclose(u_sat, u_qp, rtol=1e-12, atol=1e-12)
        saturated_somewhere += bool(np.any(np.isclose(u_sat, pmp.lb) | np.isclose(u_sat, pmp.ub)))
    assert saturated_somewhere > 50  # the check exercised the bounds, not only the interior


def test_clip_is_not_the_box_qp_minimiser_for_the_attitude_problem():
    problem = ot.load_problem("attitude", constrained=True)
    pmp = problem.pmp
    assert not pmp.saturated_is_exact
    rng = np.random.default_rng(6)
    worst = 0.0
    for _ in range(200):
        x, lam = rng.normal(size=6) * 0.2, rng.normal(size=6) * 8
        u_clip = npy(pmp.u_saturated(x, lam)).ravel()
        np.testing.assert_allclose(u_clip, np.clip(npy(pmp.u_unconstrained(x, lam)).ravel(), -0.5, 0.5), rtol=1e-14)
        u_qp = box_qp_exact(pmp.P, npy(pmp.qp_q(x, lam)).ravel(), pmp.lb, pmp.ub)
        H_clip, H_qp = float(pmp.H(x, u_clip, lam)), float(pmp.H(x, u_qp, lam))
        assert H_qp <= H_clip + 1e-12  # the clip is feasible, so never better than the argmin
        worst = max(worst, H_clip - H_qp)
        if H_clip - H_qp > 1e-6:
            assert np.abs(u_clip - u_qp).max() > 1e-4
    assert worst > 1e-3, "expected points where clipping u* is measurably not the argmin of H"


def test_require_exact_saturation_names_the_reason():
    with pytest.raises(ot.UnsupportedProblemError, match=r"my solve: needs a diagonal R"):
        ot.load_problem("attitude", constrained=True).pmp.require_exact_saturation("my solve")
    ot.load_problem("vanderpol", constrained=True).pmp.require_exact_saturation("my solve")


# ----------------------------------------------------------------------------- Jacobians
def fd_jacobian(fun, y, *args, h=1e-6):
    cols = []
    for i in range(y.size):
        e = np.zeros_like(y)
        e[i] = h * max(1.0, abs(y[i]))
        cols.append((npy(fun(y + e, *args)).ravel() - npy(fun(y - e, *args)).ravel()) / (2 * e[i]))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("name", ["paper_1d", "vanderpol", "cartpole", "attitude", "oscillator_2u"])
def test_ode_jacobian_equals_finite_differences(name):
    pmp = ot.load_problem(name).pmp
    rng = np.random.default_rng(7)
    n = 2 * pmp.nx
    for _ in range(5):
        y = rng.normal(size=n) * 0.7
        np.testing.assert_allclose(npy(pmp.ode_jac(y)), fd_jacobian(pmp.ode, y), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("name", ["paper_1d", "vanderpol", "cartpole"])
def test_smoothed_ode_jacobian_equals_finite_differences(name):
    pmp = ot.load_problem(name, constrained=True).pmp
    rng = np.random.default_rng(8)
    for eps in (1e-1, 1e-2):
        y = rng.normal(size=2 * pmp.nx) * 3
        np.testing.assert_allclose(npy(pmp.ode_smooth_jac(y, eps)), fd_jacobian(pmp.ode_smooth, y, eps, h=1e-7), rtol=1e-5, atol=1e-5)


# ----------------------------------------------------------------------------- batching
def test_batched_calls_equal_column_by_column_calls():
    problem = ot.load_problem("cartpole", constrained=True)
    pmp = problem.pmp
    rng = np.random.default_rng(9)
    m = 7
    X, LAM = rng.normal(size=(4, m)) * 0.4, rng.normal(size=(4, m))
    Y = np.vstack([X, LAM])
    batched = {
        "ode": npy(pmp.ode(Y)),
        "u": npy(pmp.u_unconstrained(X, LAM)),
        "sat": npy(pmp.u_saturated(X, LAM)),
        "q": npy(pmp.qp_q(X, LAM)),
        "rate": npy(pmp.cost_rate(Y)),
        "smooth": npy(pmp.ode_smooth(Y, 1e-2)),
    }
    assert batched["ode"].shape == (8, m) and batched["u"].shape == (1, m) and batched["rate"].shape == (1, m)
    for k in range(m):
        np.testing.assert_array_equal(batched["ode"][:, k], npy(pmp.ode(Y[:, k])).ravel())
        np.testing.assert_array_equal(batched["u"][:, k], npy(pmp.u_unconstrained(X[:, k], LAM[:, k])).ravel())
        np.testing.assert_array_equal(batched["sat"][:, k], npy(pmp.u_saturated(X[:, k], LAM[:, k])).ravel())
        np.testing.assert_array_equal(batched["q"][:, k], npy(pmp.qp_q(X[:, k], LAM[:, k])).ravel())
        np.testing.assert_array_equal(batched["rate"][:, k], npy(pmp.cost_rate(Y[:, k])).ravel())
        np.testing.assert_array_equal(batched["smooth"][:, k], npy(pmp.ode_smooth(Y[:, k], 1e-2)).ravel())
    np.testing.assert_array_equal(npy(pmp.ode.map(m)(Y)), batched["ode"])
    jac = npy(pmp.ode_jac(Y))  # horizontally stacked (8, 8) blocks, one per column
    assert jac.shape == (8, 8 * m)
    for k in range(m):
        np.testing.assert_array_equal(jac[:, 8 * k : 8 * (k + 1)], npy(pmp.ode_jac(Y[:, k])))


# ----------------------------------------------------------------------------- smoothing
def test_smooth_clip_tends_to_the_clip_within_its_stated_bound():
    pmp = ot.load_problem("paper_1d", constrained=True).pmp
    lam = np.linspace(-60.0, 60.0, 4001)
    exact = npy(pmp.u_saturated(np.zeros_like(lam)[None, :], lam[None, :])).ravel()
    np.testing.assert_array_equal(exact, np.clip(-lam, -20.1, 20.1))
    errors = []
    for eps in (1e-1, 1e-2, 1e-3, 1e-4, 1e-6):
        smooth = npy(pmp.u_smooth(np.zeros((1, lam.size)), lam[None, :], eps)).ravel()
        err = np.abs(smooth - exact).max()
        assert err <= 0.5 * eps * 40.2 * (1 + 1e-9)  # at most eps * (u_max - u_min) / 2, at a corner
        assert np.all(np.abs(smooth) < 20.1)  # strictly feasible for every eps
        errors.append(err)
    assert np.all(np.diff(errors) < 0)
    assert errors[-1] < 1e-4


def test_smooth_clip_with_a_one_sided_bound():
    pmp = ot.load_problem("paper_1d").replace(u_max=3.0).pmp
    lam = np.linspace(-10.0, 10.0, 2001)
    exact = np.minimum(-lam, 3.0)
    np.testing.assert_array_equal(npy(pmp.u_saturated(np.zeros((1, lam.size)), lam[None, :])).ravel(), exact)
    for eps in (1e-1, 1e-3, 1e-5):
        smooth = npy(pmp.u_smooth(np.zeros((1, lam.size)), lam[None, :], eps)).ravel()
        assert np.abs(smooth - exact).max() <= 0.5 * eps * 3.0 * (1 + 1e-9)
        # far below the bound nothing is smoothed away
        far = -lam < -5.0
        np.testing.assert_allclose(smooth[far], exact[far], rtol=0, atol=eps**2 * 9)


def test_smoothed_canonical_system_tends_to_the_saturated_one():
    problem = ot.load_problem("vanderpol", constrained=True)
    pmp = problem.pmp
    rng = np.random.default_rng(10)
    for _ in range(20):
        x, lam = rng.normal(size=2), rng.normal(size=2) * 8
        u_sat = npy(pmp.u_saturated(x, lam)).ravel()
        exact = np.concatenate([npy(pmp.dynamics(x, u_sat)).ravel(), npy(pmp.lam_dot(x, u_sat, lam)).ravel()])
        smooth = npy(pmp.ode_smooth(np.concatenate([x, lam]), 1e-8)).ravel()
        np.testing.assert_allclose(smooth, exact, rtol=1e-6, atol=1e-6)


def test_pmp_is_derived_once_per_problem():
    problem = ot.load_problem("vanderpol")
    assert problem.pmp is problem.pmp
    fresh = ot.derive_pmp(problem)
    y = np.array([0.3, -0.2, 1.0, 0.5])
    np.testing.assert_array_equal(npy(fresh.ode(y)), npy(problem.pmp.ode(y)))
