"""The PCRLB by Gaussian conditioning (gravnav.pcrlb_correlated): the Markov recursions exactly, then beyond them."""

import numpy as np
import pytest

from gravnav.maps.grid import GravityMap
from gravnav.pcrlb import pcrlb_full_state, pcrlb_white
from gravnav.pcrlb_correlated import (
    along_track_covariance,
    correlation,
    field_covariance_at,
    grid_field_covariance_at,
    pcrlb_correlated_misfit,
)
from tests.test_pcrlb import sinusoidal_gradient, tiny_setup  # noqa: F401 (the fixture)


@pytest.mark.parametrize("model", ["gm1", "gm2", "gm3", "gm4"])
@pytest.mark.parametrize("datum", [None, 3.0])
def test_a_markov_misfit_gives_the_recursions_bound_exactly(tiny_setup, model, datum):  # noqa: F811
    """With the covariance of a Gauss-Markov misfit, conditioning = the Tichavsky recursion with the Markov state."""
    _, _, _, idx, ins, s = tiny_setup
    g = sinusoidal_gradient(s)
    g[5:8] = np.nan  # off the map there: no measurement
    L = 4000.0
    markov = pcrlb_full_state(ins, g, s, sigma_map_mgal=1.5, map_corr_m=L, sigma_v_mgal=0.2, bias_sigma_mgal=datum,
                              match_start=10, map_error_model=model)
    batch = pcrlb_correlated_misfit(ins, g, along_track_covariance(s, 1.5, L, model), sigma_v_mgal=0.2,
                                    bias_sigma_mgal=datum, match_start=10)
    np.testing.assert_allclose(batch.position_covariance, markov.position_covariance, rtol=1e-8, atol=1e-6)
    assert batch.pcrlb_rmse_m == pytest.approx(markov.pcrlb_rmse_m, rel=1e-10)


def test_a_white_misfit_gives_the_white_bound(tiny_setup):  # noqa: F811
    _, _, _, idx, ins, s = tiny_setup
    g = sinusoidal_gradient(s)
    white = pcrlb_white(ins, g, sigma_map_mgal=1.0, sigma_v_mgal=0.3)
    batch = pcrlb_correlated_misfit(ins, g, np.eye(len(s)), sigma_v_mgal=0.3)
    np.testing.assert_allclose(batch.position_covariance, white.position_covariance, rtol=1e-8, atol=1e-6)


def test_the_smoother_the_misfit_the_lower_the_bound(tiny_setup):  # noqa: F811
    """Same sigma and 1/e point: gm1 > gm2 > ... > gm6 > Gaussian (the Matern series' limit)."""
    _, _, _, idx, ins, s = tiny_setup
    g = sinusoidal_gradient(s)
    kernels = ("gm1", "gm2", "gm3", "gm4", "gm5", "gm6", "gaussian")
    rmse = [pcrlb_correlated_misfit(ins, g, along_track_covariance(s, 1.0, 5000.0, k), sigma_v_mgal=0.1,
                                    match_start=10).pcrlb_rmse_m for k in kernels]
    print("tiny track,", " / ".join(kernels), ":", [round(r, 1) for r in rmse])
    assert rmse == sorted(rmse, reverse=True) and rmse[-1] < rmse[0]


def test_correlation_shapes_fall_to_one_over_e_at_their_length():
    for k in ("gaussian", "gm1", "gm2", "gm3", "gm4", "gm5", "gm6"):
        assert correlation(k, 0.0, 7.0) == pytest.approx(1.0, rel=1e-14)
        assert correlation(k, 7.0, 7.0) == pytest.approx(np.exp(-1.0), rel=1e-12)
    r = 2.904629975029918 * 3.0 / 7.0  # Matern 5/2 in closed form
    assert correlation("gm3", 3.0, 7.0) == pytest.approx((1 + r + r * r / 3) * np.exp(-r), rel=1e-13)
    with pytest.raises(ValueError, match="kernel"):
        correlation("gm7", 1.0, 1.0)
    with pytest.raises(ValueError, match="length_m"):
        correlation("gm1", 1.0, 0.0)


def test_the_bilinear_field_covariance_is_the_nodes_at_the_nodes_and_the_sampled_one_between():
    """At nodes: sigma^2 rho(|c_a - c_b|); between: the covariance of a Monte Carlo of node fields read bilinearly."""
    grid = GravityMap(np.zeros((6, 7)), x0=0.0, y0=0.0, dx=1000.0, dy=800.0)
    nodes = np.array([[0.0, 0.0], [2000.0, 800.0], [6000.0, 4000.0]])
    np.testing.assert_allclose(grid_field_covariance_at(grid, nodes, 2.0, 3000.0),
                               field_covariance_at(nodes, 2.0, 3000.0), rtol=1e-12)
    pts = np.array([[500.0, 400.0], [1300.0, 1700.0], [4100.0, 3900.0]])
    xy = np.stack(np.meshgrid(grid.x, grid.y), axis=-1).reshape(-1, 2)
    C_nodes = field_covariance_at(xy, 2.0, 3000.0)
    rng = np.random.default_rng(3)
    draws = rng.multivariate_normal(np.zeros(len(xy)), C_nodes, size=20000, method="eigh")
    read = np.array([grid.with_values(d.reshape(grid.shape)).interp(pts) for d in draws[:4000]])
    np.testing.assert_allclose(np.cov(read.T), grid_field_covariance_at(grid, pts, 2.0, 3000.0), atol=0.25)
    with pytest.raises(ValueError, match="on the grid"):
        grid_field_covariance_at(grid, np.array([[-10.0, 0.0]]), 1.0, 1000.0)


def test_arguments_are_checked(tiny_setup):  # noqa: F811
    _, _, _, idx, ins, s = tiny_setup
    g = sinusoidal_gradient(s)
    with pytest.raises(ValueError, match="misfit_covariance"):
        pcrlb_correlated_misfit(ins, g, np.eye(3), sigma_v_mgal=0.1)
    with pytest.raises(ValueError, match="sigma_v_mgal"):
        pcrlb_correlated_misfit(ins, g, np.eye(len(s)), sigma_v_mgal=0.0)


@pytest.mark.parametrize("method", ["bilinear", "bicubic"])
def test_the_field_covariance_is_that_of_the_read_operator(method):
    """C_e = R C_nodes R^T with R the read of each node's unit field at the points (edges and corners included)."""
    grid = GravityMap(np.zeros((6, 7)), x0=0.0, y0=0.0, dx=1000.0, dy=800.0)
    rng = np.random.default_rng(4)
    pts = np.vstack([np.column_stack([rng.uniform(0.0, 6000.0, 30), rng.uniform(0.0, 4000.0, 30)]),
                     [[0.0, 0.0], [6000.0, 4000.0], [50.0, 3990.0], [5990.0, 10.0]]])
    xy = np.stack(np.meshgrid(grid.x, grid.y), axis=-1).reshape(-1, 2)
    unit = np.eye(len(xy))
    R = np.column_stack([grid.with_values(u.reshape(grid.shape)).interp(pts, method) for u in unit])
    expected = R @ field_covariance_at(xy, 2.0, 3000.0) @ R.T
    np.testing.assert_allclose(grid_field_covariance_at(grid, pts, 2.0, 3000.0, method=method), expected,
                               rtol=1e-10, atol=1e-10)
