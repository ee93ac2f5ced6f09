"""GravityMap: exact interpolation cases, gradients, coverage, vectorization."""

import numpy as np
import pytest

from gravnav.maps.grid import GravityMap


def quadratic_map(method="bilinear"):
    x = np.arange(12.0) * 100.0
    y = np.arange(9.0) * 50.0
    X, Y = np.meshgrid(x, y)
    v = 2e-3 * X + 3e-3 * Y + 0.5e-6 * X**2 - 1e-6 * X * Y
    return GravityMap(v, 0.0, 0.0, 100.0, 50.0, method=method)


def quad(p):
    x, y = p[..., 0], p[..., 1]
    return 2e-3 * x + 3e-3 * y + 0.5e-6 * x**2 - 1e-6 * x * y


def test_nodes_are_reproduced_exactly():
    m = quadratic_map()
    X, Y = np.meshgrid(m.x, m.y)
    p = np.stack([X, Y], axis=-1)
    for method in ("bilinear", "bicubic"):
        np.testing.assert_allclose(m.interp(p, method), m.values, atol=1e-12)


def test_bilinear_is_exact_for_bilinear_functions():
    x = np.arange(5.0) * 10
    X, Y = np.meshgrid(x, x)
    m = GravityMap(1 + 2 * X + 3 * Y + 0.1 * X * Y, 0, 0, 10, 10)
    p = np.random.default_rng(1).uniform(0, 40, (1000, 2))
    exact = 1 + 2 * p[:, 0] + 3 * p[:, 1] + 0.1 * p[:, 0] * p[:, 1]
    np.testing.assert_allclose(m.interp(p), exact, rtol=1e-12)
    g = m.gradient(p)
    np.testing.assert_allclose(g[:, 0], 2 + 0.1 * p[:, 1], rtol=1e-10)
    np.testing.assert_allclose(g[:, 1], 3 + 0.1 * p[:, 0], rtol=1e-10)


def test_bicubic_is_exact_for_quadratics_in_the_interior():
    m = quadratic_map("bicubic")
    p = np.random.default_rng(2).uniform([100, 50], [1000, 350], (2000, 2))
    np.testing.assert_allclose(m.interp(p), quad(p), atol=1e-10)
    # analytic gradient of the quadratic
    g = m.gradient(p)
    np.testing.assert_allclose(g[:, 0], 2e-3 + 1e-6 * p[:, 0] - 1e-6 * p[:, 1], atol=1e-12)
    np.testing.assert_allclose(g[:, 1], 3e-3 - 1e-6 * p[:, 0], atol=1e-12)


@pytest.mark.parametrize("method", ["bilinear", "bicubic"])
def test_gradient_matches_finite_differences(method):
    rng = np.random.default_rng(3)
    m = GravityMap(rng.normal(size=(30, 40)), -500.0, 200.0, 250.0, 300.0, method=method)
    p = rng.uniform([0, 600], [9000, 8000], (500, 2))
    h = 1e-3
    g = m.gradient(p)
    fdx = (m.interp(p + [h, 0]) - m.interp(p - [h, 0])) / (2 * h)
    fdy = (m.interp(p + [0, h]) - m.interp(p - [0, h])) / (2 * h)
    np.testing.assert_allclose(g[:, 0], fdx, rtol=1e-4, atol=1e-8)
    np.testing.assert_allclose(g[:, 1], fdy, rtol=1e-4, atol=1e-8)


def test_outside_coverage_is_nan_and_nan_nodes_propagate():
    v = np.ones((5, 5))
    v[2, 2] = np.nan
    m = GravityMap(v, 0, 0, 1, 1)
    p = np.array([[-0.01, 1], [1, 4.01], [0.5, 0.5], [2.2, 2.2], [4, 4]])
    out = m.interp(p)
    assert np.isnan(out[0]) and np.isnan(out[1]) and np.isnan(out[3])
    assert out[2] == 1.0 and out[4] == 1.0
    assert m.contains(p).tolist() == [False, False, True, True, True]
    assert np.isnan(m.gradient(p[:1])).all()


def test_shapes_broadcast_over_leading_axes():
    m = quadratic_map()
    p = np.zeros((3, 4, 5, 2)) + [150.0, 75.0]
    assert m.interp(p).shape == (3, 4, 5)
    assert m.gradient(p).shape == (3, 4, 5, 2)
    with pytest.raises(ValueError, match="shape"):
        m.interp(np.zeros((4, 3)))


def test_rows_run_south_to_north():
    v = np.array([[0.0, 0.0], [10.0, 10.0]])  # north row is 10
    m = GravityMap(v, 0, 0, 1000, 1000)
    assert m.interp(np.array([500.0, 900.0])) == pytest.approx(9.0)
    assert m.gradient(np.array([500.0, 500.0]))[1] == pytest.approx(0.01)


def test_invalid_grids_are_rejected():
    with pytest.raises(ValueError, match="2-D"):
        GravityMap(np.zeros(5), 0, 0, 1, 1)
    with pytest.raises(ValueError, match="spacing"):
        GravityMap(np.zeros((3, 3)), 0, 0, -1, 1)
    with pytest.raises(ValueError, match="method"):
        GravityMap(np.zeros((3, 3)), 0, 0, 1, 1, method="nearest")


def test_content_hash_depends_on_values_and_geometry():
    m = quadratic_map()
    assert m.content_hash() == quadratic_map().content_hash()
    assert m.with_values(m.values + 1e-9).content_hash() != m.content_hash()
    moved = GravityMap(m.values, 1.0, 0.0, m.dx, m.dy)
    assert moved.content_hash() != m.content_hash()


def test_millions_of_points_vectorized():
    m = quadratic_map()
    p = np.random.default_rng(0).uniform([0, 0], [1100, 400], (2_000_000, 2))
    out = m.interp(p)
    assert out.shape == (2_000_000,) and np.isfinite(out).all()


def _reference_bilinear(gmap: GravityMap, p):
    """The bilinear value and gradient as first written (2-D indexing, np.clip, np.stack): the fast path must give
    the same bits."""
    p = np.asarray(p, dtype=np.float64)
    ny, nx = gmap.shape
    fx, fy = (p[..., 0] - gmap.x0) / gmap.dx, (p[..., 1] - gmap.y0) / gmap.dy
    tol = 1e-9
    inside = (fx >= -tol) & (fx <= nx - 1 + tol) & (fy >= -tol) & (fy <= ny - 1 + tol)
    fx = np.where(inside, np.clip(fx, 0.0, nx - 1), 0.0)
    fy = np.where(inside, np.clip(fy, 0.0, ny - 1), 0.0)
    j, i = np.minimum(fx.astype(np.intp), nx - 2), np.minimum(fy.astype(np.intp), ny - 2)
    u, v, g = fx - j, fy - i, gmap.values
    m00, m01, m10, m11 = g[i, j], g[i, j + 1], g[i + 1, j], g[i + 1, j + 1]
    m = (1 - u) * (1 - v) * m00 + u * (1 - v) * m01 + (1 - u) * v * m10 + u * v * m11
    gx = ((1 - v) * (m01 - m00) + v * (m11 - m10)) / gmap.dx
    gy = ((1 - u) * (m10 - m00) + u * (m11 - m01)) / gmap.dy
    value_only = (1 - v) * ((1 - u) * m00 + u * m01) + v * ((1 - u) * m10 + u * m11)
    grad = np.stack([np.where(inside, gx, np.nan), np.where(inside, gy, np.nan)], axis=-1)
    return np.where(inside, m, np.nan), grad, np.where(inside, value_only, np.nan)


def test_the_bilinear_fast_path_gives_the_reference_bits():
    rng = np.random.default_rng(7)
    values = rng.normal(0, 20, (37, 53))
    values[5, 7] = np.nan  # a hole propagates the same way
    gmap = GravityMap(values, x0=-1000.0, y0=250.0, dx=370.0, dy=410.0)
    span = np.array([53 * 370.0, 37 * 410.0])
    p = rng.uniform(-0.1, 1.1, (4, 500, 2)) * span + np.array([-1000.0, 250.0])  # inside, edges and outside
    p[0, :5] = [[-1000.0, 250.0], [-1000.0 + 52 * 370.0, 250.0 + 36 * 410.0], [np.nan, 0.0], [1e30, 1e30],
                [-1000.0 + 52 * 370.0 + 1e-7, 250.0]]
    m, grad, value_only = _reference_bilinear(gmap, p)
    got_m, got_grad = gmap.value_and_gradient(p)
    np.testing.assert_array_equal(got_m, m)
    np.testing.assert_array_equal(got_grad, grad)
    np.testing.assert_array_equal(gmap.interp(p), value_only)
    assert np.isnan(got_m).any() and np.isfinite(got_m).any()


@pytest.mark.parametrize("method", ["bilinear", "bicubic"])
def test_the_stencil_reproduces_interp_to_the_grid_edges(method):
    """sum(w * m.flat[k]) is the read value everywhere on the grid, the bicubic ring beyond the edge included."""
    rng = np.random.default_rng(5)
    m = GravityMap(rng.normal(size=(5, 6)), x0=-100.0, y0=50.0, dx=200.0, dy=150.0)
    p = np.column_stack([rng.uniform(-100.0, 900.0, 200), rng.uniform(50.0, 650.0, 200)])
    p = np.vstack([p, [[-100.0, 50.0], [900.0, 650.0], [-100.0, 650.0], [850.0, 60.0], [-90.0, 640.0]]])  # corners
    k, w, inside = m.stencil(p, method)
    assert inside.all() and np.allclose(w.sum(axis=-1), 1.0)
    if method == "bilinear":
        assert (w >= 0).all() and k.shape == (len(p), 4)
    np.testing.assert_allclose((w * m.values.reshape(-1)[k]).sum(axis=-1), m.interp(p, method), rtol=1e-12,
                               atol=1e-12)
    assert not m.stencil(np.array([[-500.0, 0.0]]), method)[2][0]
