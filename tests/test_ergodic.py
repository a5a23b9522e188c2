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


NORMALIZATIONS = ["orthonormal", "area"]


def normaliser(k, lengths, normalization):
    """h_k written out from its definition (docs/decisions.md), independently of basis.py."""
    lengths = np.asarray(lengths, float)
    if normalization == "area":
        return float(np.prod(lengths))
    return float(np.sqrt(np.prod([L if ki == 0 else L / 2 for ki, L in zip(k, lengths)])))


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
        out.append(total / 2 ** len(L) / normaliser(k, L, basis.normalization))
    return np.array(out)


def test_indices_and_weights():
    b = es.FourierBasis([10.0, 10.0], 8)
    assert b.indices.shape == (81, 2) and b.weights.shape == (81,)
    k = np.asarray(b.indices, float)
    np.testing.assert_allclose(b.weights, (1 + (k**2).sum(1)) ** -1.5)
    bp = es.FourierBasis([10.0, 10.0], 8, weights="paper")
    np.testing.assert_allclose(bp.weights, 1 / (1 + np.sqrt((k**2).sum(1)) ** 1.5))
    assert es.FourierBasis([1.0, 2.0, 3.0], 3).indices.shape == (64, 3)


@pytest.mark.parametrize("normalization", NORMALIZATIONS)
@pytest.mark.parametrize("lengths", [[10.0, 10.0], [2.0, 5.0], [3.0], [1.0, 2.0, 1.5]])
def test_basis_gram_matrix(lengths, normalization):
    """int_M G_j G_k by quadrature: the identity when orthonormal; for "area" the diagonal
    prod_i (1 or 1/2) / |M| (the squared norm of prod cos, over |M|^2)."""
    b = es.FourierBasis(lengths, 4 if len(lengths) < 3 else 2, normalization=normalization)
    mesh, wts = gl_grid(lengths, n=60 if len(lengths) < 3 else 30)
    G = np.asarray(b.evaluate(jnp.asarray(mesh))).reshape(-1, b.size)
    gram = G.T @ (G * wts.reshape(-1, 1))
    area = np.prod(lengths)
    expected = [1.0 if normalization == "orthonormal" else np.prod(np.where(k == 0, 1.0, 0.5)) / area
                for k in np.asarray(b.indices)]
    np.testing.assert_allclose(gram, np.diag(expected), atol=1e-12 * max(expected))
    np.testing.assert_allclose(b.squared_norms, expected, rtol=1e-13)


def test_area_basis_is_prod_cos_over_area():
    b = es.FourierBasis([10.0, 4.0], 5, normalization="area")
    p = np.array([[3.3, 1.7], [9.1, 0.2]])
    for k, col in zip(np.asarray(b.indices), np.asarray(b.evaluate(p)).T):
        expected = np.cos(k[0] * np.pi * p[:, 0] / 10.0) * np.cos(k[1] * np.pi * p[:, 1] / 4.0) / 40.0
        np.testing.assert_allclose(col, expected, atol=1e-15)


class TrigPolynomialDensity:
    """1 + sum_k a_k prod cos(k pi x / L): a density whose every mode lies in the basis."""

    def __init__(self, lengths, K, seed):
        rng = np.random.default_rng(seed)
        self.lengths = np.asarray(lengths, float)
        self.ks = np.array(list(itertools.product(range(K + 1), repeat=len(lengths))))[1:]
        self.a = 0.6 * rng.uniform(-1, 1, len(self.ks)) / len(self.ks)

    def pdf(self, points):
        points = jnp.asarray(points)
        cos = jnp.prod(jnp.cos(points[..., None, :] * self.ks * jnp.pi / self.lengths), axis=-1)
        return 1.0 + cos @ self.a


@pytest.mark.parametrize("normalization", NORMALIZATIONS)
@pytest.mark.parametrize("lengths", [[10.0, 10.0], [3.0, 1.5], [2.0]])
def test_parseval_identity(lengths, normalization):
    """For f in the span of the basis, normalized on M: int_M f^2 = sum_k phi_k^2 / int_M G_k^2
    and f = sum_k phi_k G_k / int_M G_k^2 (the reconstruction); the integral by an independent rule."""
    K = 3
    b = es.FourierBasis(lengths, K, normalization=normalization)
    dens = TrigPolynomialDensity(lengths, K, seed=len(lengths))
    phi = np.asarray(b.coefficients(dens))
    mesh, wts = gl_grid(lengths, n=40)
    f = np.asarray(dens.pdf(jnp.asarray(mesh)))
    f = f / np.sum(f * wts)                            # normalized on M
    area = np.prod(lengths)
    norms2 = np.array([1.0 if normalization == "orthonormal" else np.prod(np.where(k == 0, 1.0, 0.5)) / area
                       for k in np.asarray(b.indices)])
    assert np.sum(f**2 * wts) == pytest.approx(np.sum(phi**2 / norms2), rel=1e-11)
    np.testing.assert_allclose(b.reconstruct(phi, jnp.asarray(mesh)), f, atol=1e-11 * f.max())


@pytest.mark.parametrize("normalization", NORMALIZATIONS)
def test_gaussian_coefficients_closed_form(normalization):
    b = es.FourierBasis([10.0, 10.0], 8, normalization=normalization)
    mean, cov = np.array([4.6, 5.3]), np.array([[0.36, 0.15], [0.15, 0.25]])
    phi = np.asarray(b.coefficients(es.Gaussian(mean, cov)))
    exact = gaussian_closed_form(b, mean, cov)  # mass outside the domain ~1e-20
    assert np.max(np.abs(phi - exact)) / np.max(np.abs(exact)) < 1e-8


@pytest.mark.parametrize("normalization", NORMALIZATIONS)
def test_mixture_coefficients_closed_form(normalization):
    b = es.FourierBasis([10.0, 8.0], 6, normalization=normalization)
    w = np.array([0.3, 0.7])
    means = np.array([[3.5, 3.5], [6.5, 4.5]])  # > 7 std from every edge: no truncation
    covs = np.array([[[0.2, 0.05], [0.05, 0.15]], [[0.15, -0.05], [-0.05, 0.25]]])
    phi = np.asarray(b.coefficients(es.GaussianMixture(w, means, covs)))
    exact = sum(w[j] * gaussian_closed_form(b, means[j], covs[j]) for j in range(2))
    assert np.max(np.abs(phi - exact)) / np.max(np.abs(exact)) < 1e-8


@pytest.mark.parametrize("normalization", NORMALIZATIONS)
def test_truncated_gaussian_is_renormalized(normalization):
    b = es.FourierBasis([10.0, 10.0], 4, normalization=normalization)
    dens = es.Gaussian([0.5, 5.0], np.eye(2))  # a third of its mass is outside
    phi = np.asarray(b.coefficients(dens))
    mesh, wts = gl_grid([10.0, 10.0], n=200)
    pdf = np.asarray(dens.pdf(jnp.asarray(mesh)))
    mass = np.sum(pdf * wts)
    G = np.asarray(b.evaluate(jnp.asarray(mesh)))
    ref = np.einsum("ij,ijk->k", pdf * wts, G) / mass
    np.testing.assert_allclose(phi, ref, atol=1e-9 * np.abs(ref).max())
    # phi_0 = 1/h_0 for a normalized density: h_0 = sqrt(|M|) (orthonormal) or |M| (area)
    assert phi[0] == pytest.approx(1 / 10.0 if normalization == "orthonormal" else 1 / 100.0)


@pytest.mark.parametrize("normalization", NORMALIZATIONS)
def test_grid_density_coefficients_exact(normalization):
    rng = np.random.default_rng(0)
    values = rng.random((7, 5))
    b = es.FourierBasis([3.0, 2.0], 5, normalization=normalization)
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
            cos = [np.cos(k[0] * np.pi * mesh[..., 0] / 3.0) * np.cos(k[1] * np.pi * mesh[..., 1] / 2.0)
                   / normaliser(k, [3.0, 2.0], normalization) for k in np.asarray(b.indices)]
            total += values[i, j] * np.einsum("ij,kij->k", wts, np.array(cos))
            mass += values[i, j] * wts.sum()
    np.testing.assert_allclose(phi, total / mass, atol=1e-12)
    # pdf integrates to one on the domain and matches the cell values
    assert float(dens.pdf(jnp.array([0.1, 0.1]))) == pytest.approx(values[0, 0] / (values.sum() * hx * hy))


@pytest.mark.parametrize("normalization", NORMALIZATIONS)
def test_uniform_density_has_only_the_constant_mode(normalization):
    b = es.FourierBasis([4.0, 2.0], 5, normalization=normalization)
    phi = np.asarray(b.coefficients(es.Uniform([4.0, 2.0])))
    assert phi[0] == pytest.approx(1 / np.sqrt(8.0) if normalization == "orthonormal" else 1 / 8.0)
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


# three trajectory lengths: every other length compiles the metric's operations anew (seconds each)
@settings(max_examples=25, deadline=None)
@given(st.sampled_from([1, 2, 30]).flatmap(
    lambda n: st.lists(st.tuples(st.floats(0, 10), st.floats(0, 10)), min_size=n, max_size=n)))
def test_metric_nonnegative(points):
    assert es.ergodic_metric(np.array(points), NONNEGATIVE_BASIS, NONNEGATIVE_PHI) >= 0.0


NONNEGATIVE_BASIS = es.FourierBasis([10.0, 10.0], 4)
NONNEGATIVE_PHI = NONNEGATIVE_BASIS.coefficients(es.Gaussian([5, 5], np.eye(2)))  # once: a quadrature


@pytest.mark.parametrize("normalization", NORMALIZATIONS)
def test_bolza_metric_equals_eq14(normalization):
    """Eq. (21) with q = 0, qf = 2/T^2 equals eq. (14) with c_k = (1/N) sum_k G_k(chi_k)."""
    N, dt = 300, 0.02
    T = N * dt
    basis = es.FourierBasis([10.0, 10.0], 6, normalization=normalization)
    dens = es.Gaussian([5.0, 4.0], np.diag([0.5, 0.8]))
    prob = es.ErgodicProblem(es.unicycle(0.0), basis, dens, q=0.0, qf=2 / T**2, R=np.eye(2) * 1e-9,
                             x0=[7.0, 6.0, 0.5, 1.0], dt=dt, horizon=N, boundary=0.0)
    u = np.stack([0.1 * np.sin(np.linspace(0, 6, N)), 0.3 * np.cos(np.linspace(0, 3, N))], 1)
    xs, _ = es.rollout(prob, u)
    metric21 = float(prob.final_terms(jnp.asarray(xs[-1]))["ergodic_cost"])
    metric14 = es.ergodic_metric(xs[:-1, :2], basis, prob.phi)
    assert metric21 == pytest.approx(metric14, rel=1e-12)
    assert metric14 > (1e-4 if normalization == "orthonormal" else 1e-7)
    # eq. (14) written out: c_k and phi_k with the explicit h_k of this normalisation
    chi = xs[:-1, :2]
    ks = np.asarray(basis.indices)
    h = np.array([normaliser(k, [10.0, 10.0], normalization) for k in ks])
    c = np.mean(np.cos(chi[:, None, 0] * ks[:, 0] * np.pi / 10) * np.cos(chi[:, None, 1] * ks[:, 1] * np.pi / 10),
                axis=0) / h
    phi = np.asarray(prob.phi)  # (renormalized on M; checked against closed forms above)
    lam = (1 + np.sum(ks**2, axis=1)) ** -1.5
    assert metric14 == pytest.approx(np.sum(lam * (c - phi) ** 2), rel=1e-8)


def test_team_accumulator_rate_averages_the_area_basis_over_agents():
    """z' = (1/M) sum_j G(chi_j) - phi with G_k = prod cos / |M| ("area"), for a team of two."""
    basis = es.FourierBasis([10.0, 10.0], 3, normalization="area")
    agents = [es.models.double_integrator(2, 0.1) for _ in range(2)]
    system = es.team(agents, [4, 4], [2, 2])
    prob = es.ErgodicProblem(system, basis, es.Gaussian([5.0, 5.0], np.eye(2) * 0.25), explored=((0, 1), (4, 5)),
                             R=np.eye(4), x0=[2.0, 3.0, 0, 0, 7.5, 6.0, 0, 0], dt=0.1, horizon=5)
    x = np.array([2.0, 3.0, 0, 0, 7.5, 6.0, 0, 0])
    ks = np.asarray(basis.indices)
    G = [np.cos(ks[:, 0] * np.pi * px / 10) * np.cos(ks[:, 1] * np.pi * py / 10) / 100.0 for px, py in ((2, 3), (7.5, 6))]
    phi = gaussian_closed_form(basis, np.array([5.0, 5.0]), np.eye(2) * 0.25)
    np.testing.assert_allclose(prob.accumulator_rate(jnp.asarray(x)), 0.5 * (G[0] + G[1]) - phi, atol=1e-9)


def test_with_system_is_the_problem_built_with_that_system():
    """A problem rebuilt with another system (the study's sigma sweep) equals one built from scratch
    with it, leaf by leaf, and a system of other sizes is refused as at construction."""
    import jax
    basis = es.FourierBasis([10.0, 10.0], 4)
    density = es.Gaussian([4.0, 6.0], np.eye(2))
    build = lambda system: es.ErgodicProblem(system, basis, density, R=np.eye(2) * 0.1, x0=[3.0, 4.0, 0.5, 0.2],
                                             dt=0.05, horizon=20)
    rebuilt = build(es.unicycle(0.0)).with_system(es.unicycle(0.4))
    fresh = build(es.unicycle(0.4))
    a, b = jax.tree_util.tree_flatten(rebuilt), jax.tree_util.tree_flatten(fresh)
    assert a[1] == b[1]
    for x, y in zip(a[0], b[0]):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    with pytest.raises(ValueError, match="x0"):
        rebuilt.with_system(es.models.single_integrator(3, 0.1))
