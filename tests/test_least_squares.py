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


def quantised(th, jac=True):
    """x reaches the residual only in steps of 1e-3 (like a simulation whose output moves in
    steps): near x = 2 no step along the (smooth) Jacobian lowers the objective, so IPOPT's
    line search backtracks without end while its gradient test never passes."""
    x, y = th
    r = np.array([np.round(x, 3) - 2.0004, y - 0.5])
    return r, (np.eye(2) if jac else None)


def test_a_solve_whose_line_search_finds_no_descent_stops_at_its_best_point():
    lo, hi = np.array([-5.0, -5.0]), np.array([5.0, 5.0])
    stuck = ipopt_least_squares(quantised, np.array([0.0, 0.0]), lo, hi, max_iter=100)
    free = ipopt_least_squares(quantised, np.array([0.0, 0.0]), lo, hi, max_iter=100, stuck_iter=0)
    for res in (stuck, free):  # the best the quantised residual allows: (0.0004)²
        assert abs(res.theta[0] - 2.0) <= 5e-4 and abs(res.theta[1] - 0.5) < 1e-5
        assert res.cost == min(f for _, _, f in res.history)  # the best iterate, not IPOPT's last
    assert stuck.status == "Stuck" and not stuck.converged
    # stopped within the rule's 10 iterations of its last improvement, long before IPOPT's limit
    assert stuck.iterations < 30 and free.iterations > 2 * stuck.iterations, (stuck.iterations, free.iterations)
    assert stuck.cost <= free.cost * (1 + 1e-3) and stuck.evaluations < free.evaluations / 4
