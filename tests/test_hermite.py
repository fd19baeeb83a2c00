import jax.numpy as jnp
import numpy as np

from dtamp import _hermite


def test_reproduces_cubic_polynomials_exactly():
    rng = np.random.default_rng(0)
    coeff = rng.normal(size=(4, 3))  # a cubic per dimension
    horizon, nodes = 3.0, 7

    def poly(t, order):
        powers = [np.ones_like(t), t, t**2, t**3]
        d1 = [np.zeros_like(t), np.ones_like(t), 2 * t, 3 * t**2]
        d2 = [np.zeros_like(t), np.zeros_like(t), 2 * np.ones_like(t), 6 * t]
        basis = (powers, d1, d2)[order]
        return sum(c[None, :] * b[:, None] for c, b in zip(coeff, basis, strict=True))

    node_t = np.linspace(0, horizon, nodes)
    t = np.linspace(0, horizon, 101)
    x, dx, ddx = _hermite.sample(poly(node_t, 0), poly(node_t, 1), t, horizon)
    np.testing.assert_allclose(x, poly(t, 0), atol=1e-12)
    np.testing.assert_allclose(dx, poly(t, 1), atol=1e-11)
    np.testing.assert_allclose(ddx, poly(t, 2), atol=1e-10)


def test_interpolates_node_values_and_derivatives():
    rng = np.random.default_rng(1)
    values, rates = rng.normal(size=(5, 2)), rng.normal(size=(5, 2))
    t = np.linspace(0, 2.0, 5)
    x, dx, _ = _hermite.sample(values, rates, t, 2.0)
    np.testing.assert_allclose(x, values, atol=1e-12)
    np.testing.assert_allclose(dx, rates, atol=1e-12)


def test_jax_and_numpy_agree_and_derivative_is_consistent():
    rng = np.random.default_rng(2)
    segment = rng.normal(size=(4, 3))
    h, s = 0.7, 0.3
    x_np, dx_np, ddx_np = _hermite.evaluate(segment, s, h)
    x_j, dx_j, ddx_j = _hermite.evaluate(jnp.asarray(segment), jnp.asarray(s), h, xp=jnp)
    np.testing.assert_allclose(x_np, x_j, atol=1e-12)
    eps = 1e-6
    x_plus, _, _ = _hermite.evaluate(segment, s + eps, h)
    x_minus, _, _ = _hermite.evaluate(segment, s - eps, h)
    np.testing.assert_allclose((x_plus - x_minus) / (2 * eps * h), dx_np, atol=1e-7)
    _, d_plus, _ = _hermite.evaluate(segment, s + eps, h)
    _, d_minus, _ = _hermite.evaluate(segment, s - eps, h)
    np.testing.assert_allclose((d_plus - d_minus) / (2 * eps * h), ddx_np, atol=1e-6)
    np.testing.assert_allclose(ddx_np, ddx_j, atol=1e-10)
