"""Seeds of the sampled solves from continuous optima (generate_dataset(..., sampled=True, guesses=...)).

References: the unseeded sampled data of the same states (the same optimum where the default guess finds it),
the continuous optimum's cost (the sampled optimum holds its input over each sample: a fraction of a percent
above it), and on a torque-limited pendulum a state from which the default guess fails outright."""

import casadi as ca
import numpy as np
import pytest

import octoolbox as ot
from octoolbox import DatasetMismatchError, generate_dataset, load_problem


def _pendulum() -> ot.ControlAffineProblem:
    """theta'' = 4 sin(theta) - 0.1 theta' + u, |u| <= 1.5: from (-0.3, -0.5) the pole cannot be caught,
    the bounded optimum lets it fall and swings it back up."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    return ot.ControlAffineProblem(x, u, ca.vertcat(x[1], 4.0 * ca.sin(x[0]) - 0.1 * x[1] + u),
                                   Q=np.diag([1.0, 0.1]), R=0.5, u_min=-1.5, u_max=1.5, T=10.0, dt=0.05,
                                   name="seeded_pendulum")


@pytest.fixture(scope="module")
def paper():
    problem = load_problem("paper_1d")
    x0s = np.array([[-5.0], [-2.0], [1.0], [3.0]])
    return problem, x0s, generate_dataset(problem, x0s, workers=1, progress=False)


def test_seeded_sampled_data_are_the_unseeded_optimum_where_the_default_guess_finds_it(paper):
    problem, x0s, continuous = paper
    plain = generate_dataset(problem, x0s, sampled=True, workers=1, progress=False)
    seeded = generate_dataset(problem, x0s, sampled=True, guesses=continuous, workers=1, progress=False)
    assert seeded.metadata["generation"]["seeded"] == 4 and "seeded" not in plain.metadata["generation"]
    np.testing.assert_allclose(seeded.cost, plain.cost, rtol=1e-8)
    np.testing.assert_allclose(seeded.lam, plain.lam, atol=1e-6 * np.abs(plain.lam).max())
    # a state the guesses do not hold is solved from the default guess (counted as not seeded)
    more = np.vstack([x0s, [[0.5]]])
    partly = generate_dataset(problem, more, sampled=True, guesses=continuous, workers=1, progress=False)
    assert partly.metadata["generation"]["seeded"] == 4 and len(partly) == 5


def test_a_seed_from_the_continuous_optimum_solves_a_state_the_default_guess_fails():
    problem = _pendulum()
    x0 = np.array([[-0.3, -0.5]])
    continuous = generate_dataset(problem, x0, constrained=True, workers=1, progress=False)
    assert len(continuous) == 1
    unseeded = generate_dataset(problem, x0, constrained=True, sampled=True, workers=1, progress=False)
    assert len(unseeded) == 0 and len(unseeded.failures) == 1  # reported as failed, not stored
    seeded = generate_dataset(problem, x0, constrained=True, sampled=True, guesses=continuous, workers=1,
                              progress=False)
    assert len(seeded) == 1 and seeded.metadata["generation"]["seeded"] == 1
    # the swing-up of the continuous optimum, held over each sample: just above its cost (the other swing costs 1.9x)
    assert 0.0 <= seeded.cost[0] / continuous.cost[0] - 1.0 < 1e-3


def test_bad_guesses_are_refused(paper):
    problem, x0s, continuous = paper
    with pytest.raises(ValueError, match="guesses: seeds only the sampled problem's solves; pass sampled=True"):
        generate_dataset(problem, x0s, guesses=continuous, workers=1, progress=False)
    with pytest.raises(TypeError, match="guesses: expected a CostateDataset"):
        generate_dataset(problem, x0s, sampled=True, guesses=continuous.x, workers=1, progress=False)
    sampled = generate_dataset(problem, x0s[:1], sampled=True, workers=1, progress=False)
    with pytest.raises(ValueError, match="guesses: expected continuous data"):
        generate_dataset(problem, x0s, sampled=True, guesses=sampled, workers=1, progress=False)
    bounded = load_problem("paper_1d", constrained=True)
    with pytest.raises(ValueError, match="guesses: expected constrained data for constrained=True"):
        generate_dataset(bounded, x0s, sampled=True, constrained=True, guesses=continuous, workers=1, progress=False)
    with pytest.raises(DatasetMismatchError):
        generate_dataset(problem.replace(Q=2.0), x0s, sampled=True, guesses=continuous, workers=1, progress=False)
