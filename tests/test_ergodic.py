"""Fourier basis, densities and the ergodic metric against quadrature and closed forms."""
import itertools

import numpy as np
import jax.numpy as jnp
import pytest
from hypothesis import given, settings, strategies as st

import ergodic_sddp as es


def gl_grid(lengths, n=120):
    """Independent tensor Gauss–Legendre rule (plain, one panel per axis)."""
    g, w = np.polynomial.legendre.leggauss(n)
    nodes = [(g + 1) * L / 2 for L in lengths]
    weights = [w * L / 2 for L in lengths]
    mesh = np.stack(np.meshgrid(*nodes, indexing="ij"), -1)
    wts = np.prod(np.stack(np.meshgrid(*weights, indexing="ij"), -1), -1)
    return mesh, wts


def gaussian_closed_form(basis, mean, cov):
    """phi_k of an untruncated Gaussian: prod cos = 2^-N sum_s cos(sum s_i a_i x_i), and
    E[cos(w.x)] = cos(w.mu) exp(-w^T S w / 2)."""
    L = np.asarray(basis.lengths)
    out = []
    for k in np.asarray(basis.indices):
        a = k * np.pi / L
        total = 0.0
        for signs in itertools.product([1, -1], repeat=len(L)):
            w = np.array(signs) * a
            total += np.cos(w @ mean) * np.exp(-0.5 * w @ cov @ w)
        out.append(total / 2 ** len(L))
    return np.array(out) / np.asarray(basis.norms)


def test_indices_and_weights():
    b = es.FourierBasis([10.0, 10.0], 8)
    assert b.indices.shape == (81, 2) and b.weights.shape == (81,)
    k = np.asarray(b.indices, float)
    np.testing.assert_allclose(b.weights, (1 + (k**2).sum(1)) ** -1.5)
    bp = es.FourierBasis([10.0, 10.0], 8, weights="paper")
    np.testing.assert_allclose(bp.weights, 1 / (1 + np.sqrt((k**2).sum(1)) ** 1.5))
    assert es.FourierBasis([1.0, 2.0, 3.0], 3).indices.shape == (64, 3)


@pytest.mark.parametrize("lengths", [[10.0, 10.0], [2.0, 5.0], [3.0], [1.0, 2.0, 1.5]])
def test_basis_orthonormal(lengths):
    b = es.FourierBasis(lengths, 4 if len(lengths) < 3 else 2)
    mesh, wts = gl_grid(lengths, n=60 if len(lengths) < 3 else 30)
    G = np.asarray(b.evaluate(jnp.asarray(mesh))).reshape(-1, b.size)
    gram = G.T @ (G * wts.reshape(-1, 1))
    np.testing.assert_allclose(gram, np.eye(b.size), atol=1e-12)


def test_gaussian_coefficients_closed_form():
    b = es.FourierBasis([10.0, 10.0], 8)
    mean, cov = np.array([4.6, 5.3]), np.array([[0.36, 0.15], [0.15, 0.25]])
    phi = np.asarray(b.coefficients(es.Gaussian(mean, cov)))
    exact = gaussian_closed_form(b, mean, cov)  # mass outside the domain ~1e-20
    assert np.max(np.abs(phi - exact)) / np.max(np.abs(exact)) < 1e-8


def test_mixture_coefficients_closed_form():
    b = es.FourierBasis([10.0, 8.0], 6)
    w = np.array([0.3, 0.7])
    means = np.array([[3.5, 3.5], [6.5, 4.5]])  # > 7 std from every edge: no truncation
    covs = np.array([[[0.2, 0.05], [0.05, 0.15]], [[0.15, -0.05], [-0.05, 0.25]]])
    phi = np.asarray(b.coefficients(es.GaussianMixture(w, means, covs)))
    exact = sum(w[j] * gaussian_closed_form(b, means[j], covs[j]) for j in range(2))
    assert np.max(np.abs(phi - exact)) / np.max(np.abs(exact)) < 1e-8


def test_truncated_gaussian_is_renormalized():
    b = es.FourierBasis([10.0, 10.0], 4)
    dens = es.Gaussian([0.5, 5.0], np.eye(2))  # a third of its mass is outside
    phi = np.asarray(b.coefficients(dens))
    mesh, wts = gl_grid([10.0, 10.0], n=200)
    pdf = np.asarray(dens.pdf(jnp.asarray(mesh)))
    mass = np.sum(pdf * wts)
    G = np.asarray(b.evaluate(jnp.asarray(mesh)))
    ref = np.einsum("ij,ijk->k", pdf * wts, G) / mass
    np.testing.assert_allclose(phi, ref, atol=1e-9 * np.abs(ref).max())
    assert phi[0] == pytest.approx(1 / 10.0)  # phi_0 = 1/h_0 for a normalized density


def test_grid_density_coefficients_exact():
    rng = np.random.default_rng(0)
    values = rng.random((7, 5))
    b = es.FourierBasis([3.0, 2.0], 5)
    dens = es.GridDensity(values, [3.0, 2.0])
    phi = np.asarray(b.coefficients(dens))
    # independent: Gauss–Legendre inside every cell (the density is constant there)
    g, w = np.polynomial.legendre.leggauss(12)
    total = np.zeros(b.size)
    mass = 0.0
    hx, hy = 3.0 / 7, 2.0 / 5
    for i in range(7):
        for j in range(5):
            xs = i * hx + (g + 1) * hx / 2
            ys = j * hy + (g + 1) * hy / 2
            mesh = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1)
            wts = np.outer(w * hx / 2, w * hy / 2)
            G = np.asarray(b.evaluate(jnp.asarray(mesh)))
            total += values[i, j] * np.einsum("ij,ijk->k", wts, G)
            mass += values[i, j] * wts.sum()
    np.testing.assert_allclose(phi, total / mass, atol=1e-12)
    # pdf integrates to one on the domain and matches the cell values
    assert float(dens.pdf(jnp.array([0.1, 0.1]))) == pytest.approx(values[0, 0] / (values.sum() * hx * hy))


def test_uniform_density_has_only_the_constant_mode():
    b = es.FourierBasis([4.0, 2.0], 5)
    phi = np.asarray(b.coefficients(es.Uniform([4.0, 2.0])))
    assert phi[0] == pytest.approx(1 / np.sqrt(8.0))
    assert np.max(np.abs(phi[1:])) < 1e-12


def test_metric_zero_for_perfect_match_and_positive_otherwise():
    b = es.FourierBasis([1.0], 6)
    # equally spaced midpoints sample the uniform density exactly for low modes
    chi = ((np.arange(4000) + 0.5) / 4000)[:, None]
    assert es.ergodic_metric(chi, b, es.Uniform([1.0])) < 1e-12
    assert es.ergodic_metric(np.full((100, 1), 0.3), b, es.Uniform([1.0])) > 1e-2


@settings(max_examples=40, deadline=None)
@given(x=st.floats(-30, 30), y=st.floats(-30, 30))
def test_basis_cannot_tell_mirror_images(x, y):
    """The reason for the boundary penalty: G is even and 2L-periodic in every coordinate."""
    b = es.FourierBasis([10.0, 7.0], 5)
    p = jnp.array([x, y])
    G = b.evaluate(p)
    for q in (jnp.array([-x, y]), jnp.array([20.0 - x, y]), jnp.array([x, 14.0 - y]), jnp.array([x + 20.0, y - 14.0])):
        np.testing.assert_allclose(b.evaluate(q), G, atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 10), st.floats(0, 10)), min_size=1, max_size=30))
def test_metric_nonnegative(points):
    b = es.FourierBasis([10.0, 10.0], 4)
    assert es.ergodic_metric(np.array(points), b, es.Gaussian([5, 5], np.eye(2))) >= 0.0


def test_bolza_metric_equals_eq14():
    """Eq. (21) with q = 0, qf = 2/T^2 equals eq. (14) with c_k = (1/N) sum_k G_k(chi_k)."""
    N, dt = 300, 0.02
    T = N * dt
    basis = es.FourierBasis([10.0, 10.0], 6)
    dens = es.Gaussian([5.0, 4.0], np.diag([0.5, 0.8]))
    prob = es.ErgodicProblem(es.unicycle(0.0), basis, dens, q=0.0, qf=2 / T**2, R=np.eye(2) * 1e-9,
                             x0=[7.0, 6.0, 0.5, 1.0], dt=dt, horizon=N, boundary=0.0)
    u = np.stack([0.1 * np.sin(np.linspace(0, 6, N)), 0.3 * np.cos(np.linspace(0, 3, N))], 1)
    xs, _ = es.rollout(prob, u)
    metric21 = float(prob.final_terms(jnp.asarray(xs[-1]))["metric"])
    metric14 = es.ergodic_metric(xs[:-1, :2], basis, prob.phi)
    assert metric21 == pytest.approx(metric14, rel=1e-12)
    assert metric14 > 1e-4
