"""Declaration and validation of ControlAffineProblem.

Every bad declaration must raise its own exception class (all ValueError subclasses) at
construction, with a message that names the offending argument. Good declarations must be
split into f(x) + g(x) u exactly, be immutable, and fingerprint by meaning, not by the
names of their symbols.
"""

import dataclasses

import casadi as ca
import numpy as np
import pytest

import octoolbox as ot


def scalar_problem(**changes):
    """The paper's 1-D problem declared inline: xdot = -x^2 + x + u, Q = R = 1."""
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    kwargs = dict(Q=1.0, R=1.0, T=10.0, dt=0.05, name="scalar")
    kwargs.update(changes)
    xdot = kwargs.pop("xdot", -x**2 + x + u)
    return ot.ControlAffineProblem(kwargs.pop("x", x), kwargs.pop("u", u), xdot, **kwargs)


def two_input_problem(**changes):
    """A 2-state, 2-input problem with a state-dependent input matrix g(x)."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 2)
    xdot = ca.vertcat(x[1] + ca.cos(x[0]) * u[0], -ca.sin(x[0]) + x[0] * x[1] + u[1] + x[1] ** 2 * u[0])
    kwargs = dict(Q=np.eye(2), R=np.array([[2.0, 0.5], [0.5, 1.0]]), T=5.0, dt=0.05, name="two_input")
    kwargs.update(changes)
    return ot.ControlAffineProblem(x, u, kwargs.pop("xdot", xdot), **kwargs)


# ----------------------------------------------------------------------------- hierarchy
@pytest.mark.parametrize(
    "exc",
    [ot.ShapeError, ot.NotAffineError, ot.FreeSymbolError, ot.NotSymmetricError, ot.NotDefiniteError,
     ot.NonFiniteError, ot.BoundsError, ot.NotEquilibriumError, ot.ProblemDefinitionError],
)
def test_every_declaration_error_is_a_problem_definition_error_and_a_value_error(exc):
    assert issubclass(exc, ot.ProblemDefinitionError)
    assert issubclass(exc, ValueError)


# ----------------------------------------------------------------------------- affinity
@pytest.mark.parametrize("make_rhs", [lambda x, u: x + u**2, lambda x, u: ca.sin(u) - x, lambda x, u: x * ca.exp(u)])
def test_non_affine_scalar_dynamics_raise_not_affine_naming_the_equation(make_rhs):
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    with pytest.raises(ot.NotAffineError, match=r"xdot: state equation 0 .*not affine in u"):
        ot.ControlAffineProblem(x, u, make_rhs(x, u), Q=1.0, R=1.0)


def test_non_affine_second_equation_is_named_by_its_index():
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
    xdot = ca.vertcat(x[1] + u[0], x[2] + u[0] * u[1], -x[0] + u[1])  # bilinear in u: not affine
    with pytest.raises(ot.NotAffineError, match=r"state equation 1 \(xdot\[1\]"):
        ot.ControlAffineProblem(x, u, xdot, Q=np.eye(3), R=np.eye(2))


def test_affine_but_state_dependent_input_matrix_is_accepted():
    problem = two_input_problem()
    assert (problem.nx, problem.nu) == (2, 2)


# ----------------------------------------------------------------------------- weights
def test_R_not_positive_definite_raises_not_definite():
    with pytest.raises(ot.NotDefiniteError, match=r"R: expected a positive definite matrix.*-1"):
        scalar_problem(R=-1.0)
    with pytest.raises(ot.NotDefiniteError, match=r"^R: "):
        scalar_problem(R=0.0)
    # symmetric, indefinite 2x2 R (eigenvalues 3 and -1)
    with pytest.raises(ot.NotDefiniteError, match=r"^R: .*smallest eigenvalue -1"):
        two_input_problem(R=np.array([[1.0, 2.0], [2.0, 1.0]]))


def test_Q_not_psd_raises_not_definite_but_psd_singular_Q_is_accepted():
    with pytest.raises(ot.NotDefiniteError, match=r"^Q: expected a positive semi-definite matrix.*-0\.5"):
        two_input_problem(Q=np.diag([1.0, -0.5]))
    problem = two_input_problem(Q=np.diag([1.0, 0.0]))  # PSD, singular: allowed
    assert np.array_equal(problem.Q, np.diag([1.0, 0.0]))


@pytest.mark.parametrize("arg", ["Q", "R"])
def test_non_symmetric_weights_raise_not_symmetric(arg):
    bad = np.array([[2.0, 0.3], [0.0, 2.0]])
    with pytest.raises(ot.NotSymmetricError, match=rf"^{arg}: expected a symmetric matrix.*0\.3"):
        two_input_problem(**{arg: bad})


# ----------------------------------------------------------------------------- bounds
def test_u_min_above_u_max_raises_bounds_error_naming_the_index():
    with pytest.raises(ot.BoundsError, match=r"u_min, u_max: expected u_min <= u_max, got u_min\[1\] = 2\.0 > u_max\[1\] = 1\.0"):
        two_input_problem(u_min=[-1.0, 2.0], u_max=[1.0, 1.0])


def test_infinite_bounds_on_the_wrong_side_and_unholdable_target_input_raise_bounds_error():
    with pytest.raises(ot.BoundsError, match=r"^u_min: \+inf"):
        scalar_problem(u_min=np.inf)
    with pytest.raises(ot.BoundsError, match=r"^u_max: -inf"):
        scalar_problem(u_max=-np.inf)
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    # x_target = 2 needs u_target = 2 (-(4) + 2 + 2 = 0), which a bound of 1 excludes
    with pytest.raises(ot.BoundsError, match=r"^u_target: u_target\[0\] = 2\.0 lies outside"):
        ot.ControlAffineProblem(x, u, -x**2 + x + u, Q=1.0, R=1.0, x_target=2.0, u_target=2.0, u_min=-1.0, u_max=1.0)


def test_none_and_infinite_bounds_mean_unbounded():
    a = scalar_problem()
    b = scalar_problem(u_min=-np.inf, u_max=np.inf)
    assert not a.is_bounded and not b.is_bounded
    assert a.fingerprint == b.fingerprint
    c = scalar_problem(u_max=3.0)  # one-sided
    assert c.is_bounded and c.u_min[0] == -np.inf and c.u_max[0] == 3.0


# ----------------------------------------------------------------------------- shapes
@pytest.mark.parametrize(
    "changes, pattern",
    [
        (dict(Q=np.eye(3)), r"^Q: expected shape \(2, 2\), got shape \(3, 3\)"),
        (dict(Q=np.ones(2)), r"^Q: expected shape \(2, 2\), got shape \(2,\)"),
        (dict(R=np.eye(3)), r"^R: expected shape \(2, 2\), got shape \(3, 3\)"),
        (dict(R=1.0), r"^R: expected shape \(2, 2\), got shape \(\)"),
        (dict(u_min=[-1.0, -1.0, -1.0]), r"^u_min: expected shape \(2,\), got shape \(3,\)"),
        (dict(u_max=np.ones((2, 2))), r"^u_max: expected shape \(2,\), got shape \(2, 2\)"),
        (dict(x_target=[0.0, 0.0, 0.0]), r"^x_target: expected shape \(2,\), got shape \(3,\)"),
        (dict(u_target=[0.0]), r"^u_target: expected shape \(2,\), got shape \(1,\)"),
    ],
)
def test_wrong_shapes_raise_shape_error_naming_the_argument(changes, pattern):
    with pytest.raises(ot.ShapeError, match=pattern):
        two_input_problem(**changes)


def test_wrong_xdot_shape_raises_shape_error():
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    with pytest.raises(ot.ShapeError, match=r"^xdot: expected shape \(2, 1\) .*got shape \(3, 1\)"):
        ot.ControlAffineProblem(x, u, ca.vertcat(x[1], u, x[0]), Q=np.eye(2), R=1.0)
    with pytest.raises(ot.ShapeError, match=r"^xdot: expected shape \(2, 1\)"):
        ot.ControlAffineProblem(x, u, x[1] + u, Q=np.eye(2), R=1.0)


def test_x_must_be_a_column_of_symbols():
    x, u = ca.SX.sym("x", 1, 2), ca.SX.sym("u")
    with pytest.raises(ot.ShapeError, match=r"^x: expected a column vector of shape \(n, 1\)"):
        ot.ControlAffineProblem(x, u, ca.vertcat(u, u), Q=np.eye(2), R=1.0)
    y = ca.SX.sym("y")
    with pytest.raises(ot.ProblemDefinitionError, match=r"^x: every entry must be a distinct free symbol"):
        ot.ControlAffineProblem(2 * y, u, -y + u, Q=1.0, R=1.0)


# ----------------------------------------------------------------------------- NaN / inf
@pytest.mark.parametrize(
    "changes, arg",
    [
        (dict(Q=np.array([[1.0, 0.0], [0.0, np.nan]])), "Q"),
        (dict(R=np.array([[np.nan, 0.0], [0.0, 1.0]])), "R"),
        (dict(Q=np.diag([1.0, np.inf])), "Q"),
        (dict(u_min=[np.nan, -1.0]), "u_min"),
        (dict(u_max=[1.0, np.nan]), "u_max"),
        (dict(x_target=[0.0, np.nan]), "x_target"),
        (dict(x_target=[np.inf, 0.0]), "x_target"),
        (dict(u_target=[np.nan, 0.0]), "u_target"),
    ],
)
def test_nan_or_inf_where_not_allowed_raise_non_finite(changes, arg):
    with pytest.raises(ot.NonFiniteError, match=rf"^{arg}: contains (NaN|an infinity)"):
        two_input_problem(**changes)


@pytest.mark.parametrize("arg", ["T", "dt"])
def test_non_finite_horizon_or_step_raise_non_finite(arg):
    with pytest.raises(ot.NonFiniteError, match=rf"^{arg}: expected a finite positive number"):
        scalar_problem(**{arg: np.nan})


# ----------------------------------------------------------------------------- targets
def test_target_that_is_not_an_equilibrium_raises_not_equilibrium():
    with pytest.raises(ot.NotEquilibriumError, match=r"x_target, u_target: expected an equilibrium .*xdot = \[-2\.\]"):
        scalar_problem(x_target=2.0)  # -4 + 2 + 0 = -2


def test_non_trivial_equilibrium_target_is_accepted():
    one = scalar_problem(x_target=1.0)  # -1 + 1 + 0 = 0
    two = scalar_problem(x_target=2.0, u_target=2.0)  # -4 + 2 + 2 = 0
    assert one.x_target[0] == 1.0 and two.u_target[0] == 2.0


# ----------------------------------------------------------------------------- symbols
def test_extra_free_symbol_raises_free_symbol_error_naming_it():
    x, u, k = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("gain")
    with pytest.raises(ot.FreeSymbolError, match=r"^xdot: depends on symbol\(s\) \['gain'\] that are neither x nor u"):
        ot.ControlAffineProblem(x, u, -k * x + u, Q=1.0, R=1.0)


def test_mx_symbols_raise_problem_definition_error():
    x, u = ca.MX.sym("x"), ca.MX.sym("u")
    with pytest.raises(ot.ProblemDefinitionError, match=r"^x: expected a CasADi SX symbol, got an MX"):
        ot.ControlAffineProblem(x, u, -x + u, Q=1.0, R=1.0)
    xs, us = ca.SX.sym("x"), ca.SX.sym("u")
    with pytest.raises(ot.ProblemDefinitionError, match=r"^u: expected a CasADi SX symbol, got an MX"):
        ot.ControlAffineProblem(xs, ca.MX.sym("u"), -xs + us, Q=1.0, R=1.0)


def test_shared_symbols_between_x_and_u_raise():
    x = ca.SX.sym("x", 2)
    with pytest.raises(ot.ProblemDefinitionError, match=r"x and u: share the symbol"):
        ot.ControlAffineProblem(x, x[0], ca.vertcat(x[1], x[0]), Q=np.eye(2), R=1.0)


# ----------------------------------------------------------------------------- grid
def test_T_over_dt_must_be_an_integer():
    with pytest.raises(ot.ProblemDefinitionError, match=r"^T, dt: T / dt must be a positive integer.*T / dt = 333\.333"):
        scalar_problem(dt=0.03)
    problem = scalar_problem(T=10.0, dt=0.05)
    assert problem.N == 200 and problem.t_grid.shape == (201,)
    assert problem.t_grid[-1] == 10.0


@pytest.mark.parametrize("arg, value", [("T", -1.0), ("dt", 0.0), ("T", "10"), ("dt", True)])
def test_non_positive_or_non_numeric_horizon_raise(arg, value):
    with pytest.raises(ot.ProblemDefinitionError, match=rf"^{arg}: expected a"):
        scalar_problem(**{arg: value})


def test_empty_name_raises():
    with pytest.raises(ot.ProblemDefinitionError, match=r"^name: expected a non-empty string"):
        scalar_problem(name="  ")


# ----------------------------------------------------------------------------- f / g split
def test_f_g_split_matches_hand_derivation_at_random_points():
    problem = two_input_problem()
    pmp = problem.pmp
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = rng.normal(size=2) * 2
        u = rng.normal(size=2)
        f_hand = np.array([x[1], -np.sin(x[0]) + x[0] * x[1]])
        g_hand = np.array([[np.cos(x[0]), 0.0], [x[1] ** 2, 1.0]])
        np.testing.assert_allclose(np.array(pmp.f(x)).ravel(), f_hand, rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(np.array(pmp.g(x)), g_hand, rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(np.array(pmp.dynamics(x, u)).ravel(), f_hand + g_hand @ u, rtol=1e-13, atol=1e-13)


def test_f_g_split_of_shipped_problems():
    p1 = ot.load_problem("paper_1d")
    for x in (-3.0, 0.5, 4.0):
        assert float(p1.pmp.f(x)) == pytest.approx(-x * x + x, rel=1e-15, abs=1e-15)
        assert float(p1.pmp.g(x)) == 1.0
    vdp = ot.load_problem("vanderpol")
    x = np.array([1.3, -0.7])
    np.testing.assert_allclose(np.array(vdp.pmp.f(x)).ravel(), [x[1], 2.0 * (1 - x[0] ** 2) * x[1] - x[0]], rtol=1e-15)
    np.testing.assert_array_equal(np.array(vdp.pmp.g(x)).ravel(), [0.0, 1.0])
    att = ot.load_problem("attitude")
    g = np.array(att.pmp.g(np.array([0.1, -0.2, 0.3, 0.5, 0.1, -0.4])))
    np.testing.assert_allclose(g, np.vstack([np.zeros((3, 3)), np.diag([1 / 10, 1 / 15, 1 / 20])]), atol=1e-15)


# ----------------------------------------------------------------------------- immutability
def test_replace_returns_a_validated_copy_and_leaves_the_original():
    problem = scalar_problem()
    bounded = problem.replace(u_min=-2.0, u_max=2.0)
    assert bounded is not problem
    assert bounded.is_bounded and not problem.is_bounded
    assert bounded.u_max[0] == 2.0 and np.isinf(problem.u_max[0])
    assert problem.bounded(-2.0, 2.0).fingerprint == bounded.fingerprint
    assert bounded.unbounded().fingerprint == problem.fingerprint
    with pytest.raises(ot.BoundsError, match=r"u_min\[0\] = 3\.0 > u_max\[0\] = 2\.0"):
        problem.replace(u_min=3.0, u_max=2.0)
    with pytest.raises(ot.NotDefiniteError, match=r"^R: "):
        problem.replace(R=-1.0)


def test_replace_rejects_unknown_fields_with_type_error():
    with pytest.raises(TypeError, match=r"replace: unknown field\(s\) \['umax'\]"):
        scalar_problem().replace(umax=1.0)


def test_problem_is_immutable():
    problem = scalar_problem()
    with pytest.raises(dataclasses.FrozenInstanceError):
        problem.Q = np.array([[2.0]])
    with pytest.raises(dataclasses.FrozenInstanceError):
        problem.T = 20.0
    with pytest.raises(ValueError, match="read-only"):
        problem.Q[0, 0] = 2.0
    with pytest.raises(ValueError, match="read-only"):
        problem.u_max[0] = 2.0
    assert problem.Q[0, 0] == 1.0


def test_unknown_constructor_keyword_raises_type_error():
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    with pytest.raises(TypeError, match="horizon"):
        ot.ControlAffineProblem(x, u, -x + u, Q=1.0, R=1.0, horizon=3.0)


# ----------------------------------------------------------------------------- fingerprint
def test_fingerprint_ignores_symbol_names_and_problem_name():
    a = scalar_problem(name="first")
    xb, ub = ca.SX.sym("position"), ca.SX.sym("force")
    b = ot.ControlAffineProblem(xb, ub, -xb**2 + xb + ub, Q=1.0, R=1.0, T=10.0, dt=0.05, name="second")
    assert a.fingerprint == b.fingerprint
    assert a == b.replace(name="first") and hash(a) == hash(b.replace(name="first"))


@pytest.mark.parametrize(
    "changes",
    [dict(Q=1.5), dict(R=2.0), dict(u_max=20.0), dict(T=20.0), dict(dt=0.1), dict(x_target=1.0)],
)
def test_fingerprint_changes_with_every_part_of_the_definition(changes):
    assert scalar_problem().fingerprint != scalar_problem(**changes).fingerprint


def test_fingerprint_changes_with_a_dynamics_coefficient():
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    a = scalar_problem()
    b = scalar_problem(x=x, u=u, xdot=-x**2 + 1.001 * x + u)
    assert a.fingerprint != b.fingerprint
    assert a != b
