"""The small bounded least-squares solver (IPOPT with a Gauss-Newton Hessian) against known optima."""
import numpy as np

from deccasadi.fit.least_squares import ipopt_least_squares


def rosenbrock(th, jac=True):
    x, y = th
    r = np.array([10 * (y - x**2), 1 - x])
    return r, (np.array([[-20 * x, 10.0], [-1.0, 0.0]]) if jac else None)


def test_unconstrained_optimum_is_found_and_called_converged():
    res = ipopt_least_squares(rosenbrock, np.array([-1.2, 1.0]), np.array([-5.0, -5.0]), np.array([5.0, 5.0]))
    np.testing.assert_allclose(res.theta, [1.0, 1.0], atol=1e-8)
    assert res.converged and res.cost < 1e-20


def test_bound_constrained_optimum_matches_the_analytic_one():
    # with x <= 0.5 the optimum is on the bound, y = x² (the first residual vanishes): cost (1 - 0.5)²
    res = ipopt_least_squares(rosenbrock, np.array([-1.2, 1.0]), np.array([-5.0, -5.0]), np.array([0.5, 5.0]))
    np.testing.assert_allclose(res.theta, [0.5, 0.25], atol=1e-6)
    assert abs(res.cost - 0.25) < 1e-9 and res.converged


def test_an_iteration_limit_short_of_the_optimum_is_not_converged():
    res = ipopt_least_squares(rosenbrock, np.array([-1.2, 1.0]), np.array([-5.0, -5.0]), np.array([5.0, 5.0]),
                              max_iter=2)
    assert not res.converged and res.cost > 1e-6
