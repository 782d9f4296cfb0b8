"""Vision sensor model: eqs 2.17-2.23 (Figs 2.11, 2.14, 2.15), depth-map scatter (Fig. 4.7)."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from impep.models.bvm import BVMConfig
from impep.models.camera import StereoCameraModel
from impep.models.errors import ConfigError
from impep.models.sensors import vision
from impep.models.sensors.vision import (
    depth_to_loglik,
    depth_to_loglik_reference,
    direct_model,
    elementary_dirac,
    elementary_gaussian,
    make_depth_to_loglik,
    occupancy_posterior,
)

# The line of sight of Figs 2.14-2.15: N = 40, 1-11 m (b ~ 1.2589 in millimetres).
THESIS = BVMConfig(n_distance=40, rho_min=1.0, rho_max=11.0, d_theta_deg=1, d_phi_deg=2)
C14 = 13  # thesis cell C = 14, zero-based
P_EMPTY = 0.9

SMALL_CFG = BVMConfig(n_distance=10, rho_min=1.0, rho_max=11.0, d_theta_deg=5, d_phi_deg=5)
SMALL_CAM = StereoCameraModel(width=64, height=48, focal_px=60.0, baseline_m=0.12)


def _phi(x: float) -> float:
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


# ------------------------------------------------------------------------ elementary models
def test_dirac_model_is_the_identity_with_an_empty_no_detection_column():
    model = elementary_dirac(4)
    assert model.shape == (4, 5)
    assert np.array_equal(model[:, :4], np.eye(4)) and not model[:, 4].any()
    with pytest.raises(ConfigError, match="n_cells"):
        elementary_dirac(0)


def test_gaussian_elementary_model_matches_hand_computed_cell_masses():
    # Cell 13, sigma = 1 mm (Fig. 2.14 bottom): metric normal at rho_min + u b^13.5, integrated
    # over each cell's distance interval.
    model = elementary_gaussian(THESIS, 0.001)
    edges = THESIS.distance_edges()
    mu = 1.0 + 0.001 * THESIS.base ** 13.5
    for z in (11, 12, 13, 14, 15):
        expected = _phi((edges[z + 1] - mu) / 0.001) - _phi((edges[z] - mu) / 0.001)
        assert model[13, z] == pytest.approx(expected, abs=1e-12)
    assert model[13, 13] == pytest.approx(0.9894, abs=1e-4)  # Phi(2.73) - Phi(-2.44)
    assert int(model[13].argmax()) == 13


def test_gaussian_mass_below_the_first_cell_goes_to_cell_0_and_beyond_to_no_detection():
    sigma = 3.0  # metres: wide enough to reach both ends
    model = elementary_gaussian(THESIS, sigma)
    edges = THESIS.distance_edges()
    mu0 = 1.0 + 0.001 * THESIS.base ** 0.5
    assert model[0, 0] == pytest.approx(_phi((edges[1] - mu0) / sigma), abs=1e-12)
    mu_last = 1.0 + 0.001 * THESIS.base ** 39.5
    assert model[39, 40] == pytest.approx(1.0 - _phi((edges[-1] - mu_last) / sigma), abs=1e-12)
    assert model[0, 0] > 0.5  # includes the "negative distances" of a plain normal law


@given(sigma=st.floats(1e-4, 20.0), n=st.integers(1, 45))
def test_gaussian_rows_are_distributions(sigma, n):
    cfg = BVMConfig(n_distance=n, rho_min=0.5, rho_max=8.0, d_theta_deg=10, d_phi_deg=10)
    model = elementary_gaussian(cfg, sigma)
    assert model.shape == (n, n + 1)
    assert np.all(model >= 0)
    assert np.allclose(model.sum(axis=1), 1.0, atol=1e-12)


def test_gaussian_model_vectorises_over_sigma_and_rejects_bad_sigma():
    models = elementary_gaussian(SMALL_CFG, [0.01, 0.1, 1.0])
    assert models.shape == (3, 10, 11)
    assert np.allclose(models[1], elementary_gaussian(SMALL_CFG, 0.1))
    for bad in (0.0, -1.0, np.nan, np.inf):
        with pytest.raises(ConfigError, match="sigma_rho"):
            elementary_gaussian(SMALL_CFG, bad)


# ------------------------------------------------------------------------------ direct model
def test_direct_model_dirac_closed_forms_fig_2_14_top():
    n, c, p = 40, C14, P_EMPTY
    occ, emp = direct_model(n, c, p, elementary_dirac(n))
    z = np.arange(n)
    expected_occ = np.where(z < c, p ** z * (1 - p), 0.0)
    expected_occ[c] = p ** c
    expected_emp = np.where(z < c, p ** z * (1 - p), p ** np.maximum(z - 1, 0) * (1 - p))
    expected_emp[c] = 0.0
    assert np.allclose(occ[:n], expected_occ, atol=1e-15)
    assert np.allclose(emp[:n], expected_emp, atol=1e-15)
    assert occ[n] == pytest.approx(0.0, abs=1e-15)
    assert emp[n] == pytest.approx(p ** (n - 1), abs=1e-15)  # the empty line of sight


def _brute_force(n, c, p, model):
    """P(Z | O_C C) by enumerating every state of the other cells (Definition 1)."""
    occ = np.zeros(n + 1)
    emp = np.zeros(n + 1)
    others = [k for k in range(n) if k != c]
    for states in itertools.product((0, 1), repeat=n - 1):
        prob = np.prod([p if s == 0 else 1 - p for s in states])
        line = dict(zip(others, states, strict=True))
        for o_c, out in ((1, occ), (0, emp)):
            line[c] = o_c
            first = next((k for k in range(n) if line[k] == 1), None)
            if first is None:
                out[n] += prob  # nothing occupied: "No Detection"
            else:
                out += prob * model[first]
    return occ, emp


@pytest.mark.parametrize("n", [1, 2, 5, 7])
def test_direct_model_equals_marginalising_every_line_of_sight_state(n):
    rng = np.random.default_rng(n)
    model = rng.dirichlet(np.ones(n + 1), size=n)
    for c in range(n):
        for p in (0.3, 0.9):
            occ, emp = direct_model(n, c, p, model)
            bf_occ, bf_emp = _brute_force(n, c, p, model)
            assert np.allclose(occ, bf_occ, atol=1e-13)
            assert np.allclose(emp, bf_emp, atol=1e-13)


@given(n=st.integers(1, 30), data=st.data(), p=st.floats(0.01, 0.99))
def test_direct_model_outputs_are_normalised(n, data, p):
    c = data.draw(st.integers(0, n - 1))
    seed = data.draw(st.integers(0, 2**31 - 1))
    model = np.random.default_rng(seed).dirichlet(np.ones(n + 1), size=n)
    occ, emp = direct_model(n, c, p, model)
    for out in (occ, emp):
        assert out.shape == (n + 1,)
        assert np.all(out >= 0)
        assert out.sum() == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("model", [elementary_dirac(40), elementary_gaussian(THESIS, 0.001)],
                         ids=["dirac", "gaussian-1mm"])
def test_fig_2_14_caption_statements_hold(model):
    occ, emp = direct_model(40, C14, P_EMPTY, model)
    far_before = slice(0, C14 - 3)
    assert np.allclose(occ[far_before], emp[far_before], rtol=1e-9)  # Z << C: equal
    assert occ[C14] > 100 * emp[C14]  # Z = C: occupied >> empty
    far_after = slice(C14 + 3, 40)
    assert np.all(occ[far_after] < 1e-12)  # Z >> C: occluded when C is occupied
    assert np.all(emp[far_after] > 1e-3)  # ...but possible when C is empty


def test_direct_model_vectorises_over_cells_and_lines():
    n = 12
    models = elementary_gaussian(BVMConfig(n_distance=n, rho_min=1.0, rho_max=11.0,
                                           d_theta_deg=10, d_phi_deg=10), [0.02, 0.2, 2.0])
    occ, emp = direct_model(n, np.arange(n), 0.8, models[:, None])  # every cell of 3 lines
    assert occ.shape == emp.shape == (3, n, n + 1)
    for line in range(3):
        for c in (0, 5, n - 1):
            single = direct_model(n, c, 0.8, models[line])
            assert np.allclose(occ[line, c], single[0]) and np.allclose(emp[line, c], single[1])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"elementary": np.eye(3, 5)}, "shape"),
        ({"cell": 3}, "cell"),
        ({"cell": -1}, "cell"),
        ({"cell": 1.5}, "cell"),
        ({"p_empty": 0.0}, "p_empty"),
        ({"p_empty": 1.0}, "p_empty"),
        ({"elementary": np.full((3, 4), 0.3)}, "probability"),
    ],
)
def test_direct_model_rejects_bad_input(kwargs, match):
    args = {"n_cells": 3, "cell": 1, "p_empty": 0.5, "elementary": elementary_dirac(3)}
    args.update(kwargs)
    with pytest.raises(ConfigError, match=match):
        direct_model(**args)


# ------------------------------------------------------------------- Fig. 2.15 inference
@pytest.mark.parametrize("sigma_rho, reading_m", [(0.02, 1.2), (0.1, 2.0), (0.1, 5.0)])
def test_fig_2_15_inference_occupied_at_reading_empty_in_front_prior_behind(sigma_rho,
                                                                            reading_m):
    z = int(THESIS.distance_index(reading_m))
    post = occupancy_posterior(P_EMPTY, elementary_gaussian(THESIS, sigma_rho), z)
    assert post.shape == (40,)
    assert post[z] > 0.85  # occupied near the reading
    assert np.all(post[: z - 3] < 0.01)  # empty in front (Elfes's free space)
    assert np.allclose(post[z + 2:], 0.5, atol=0.01)  # occluded: the prior remains
    assert np.all(post[max(z - 2, 0): z] < post[z])


def test_no_detection_reading_makes_the_whole_line_of_sight_more_empty():
    post = occupancy_posterior(P_EMPTY, elementary_gaussian(THESIS, 0.05), 40)
    assert np.all(post < 0.5)


def test_occupancy_posterior_validates_its_arguments():
    model = elementary_dirac(5)
    with pytest.raises(ConfigError, match="reading"):
        occupancy_posterior(0.9, model, 6)
    with pytest.raises(ConfigError, match="prior"):
        occupancy_posterior(0.9, model, 2, prior=1.0)
    with pytest.raises(ConfigError, match="elementary"):
        occupancy_posterior(0.9, model[None], 2)


# ------------------------------------------------------------------------ depth-map scatter
def test_fast_atan2_matches_numpy():
    rng = np.random.default_rng(0)
    y = np.concatenate([rng.normal(size=5000), [0.0, -0.0, 1.0, -1.0, 0.0]]).astype(np.float32)
    x = np.concatenate([rng.normal(size=5000), [1.0, -1.0, 0.0, 0.0, -1.0]]).astype(np.float32)
    fast = np.asarray(vision._fast_atan2(jnp.asarray(y), jnp.asarray(x)), np.float64)
    assert np.max(np.abs(fast - np.arctan2(y.astype(np.float64), x.astype(np.float64)))) < 1e-6


def _stable_scene(cfg, cam, view, rng, margin=2e-3):
    """A random depth map whose pixels are all away from cell boundaries (float32 flips)."""
    depth = rng.uniform(0.3, 14.0, (cam.height, cam.width))
    u, v = cam.pixel_grid()
    x, y, z = cam.points_from_depth(u, v, depth, view)
    rho = np.sqrt(x * x + y * y + z * z)
    theta = np.arctan2(x, z)
    phi = np.arctan2(y, np.hypot(x, z))
    near = np.zeros(depth.shape, bool)
    for value, low, step in ((theta, cfg.theta_min, cfg.d_theta), (phi, cfg.phi_min, cfg.d_phi)):
        frac = (value - low) / step
        near |= np.abs(frac - np.round(frac)) < margin
    beyond_gap = rho > cfg.rho_min + cfg.log_unit
    log_index = np.log(np.where(beyond_gap, rho - cfg.rho_min, 1.0) / cfg.log_unit) / np.log(
        cfg.base)
    near |= beyond_gap & (np.abs(log_index - np.round(log_index)) < margin)
    near |= np.abs(rho - cfg.rho_min - cfg.log_unit) < margin * cfg.log_unit
    depth[near] = np.nan
    return depth


@pytest.mark.parametrize("view, with_confidence",
                         [("left", True), ("right", False), ("cyclopean", True),
                          ("cyclopean", False)])
def test_jitted_scatter_matches_the_exact_float64_reference(view, with_confidence):
    rng = np.random.default_rng(7)
    depth = _stable_scene(SMALL_CFG, SMALL_CAM, view, rng)
    confidence = None
    if with_confidence:
        confidence = rng.uniform(0.0, 1.0, depth.shape)
        confidence[rng.random(depth.shape) < 0.05] = 0.0
    lo, le, info = depth_to_loglik(SMALL_CFG, depth, confidence, SMALL_CAM, view=view,
                                   return_info=True)
    ref_lo, ref_le, ref_info = depth_to_loglik_reference(SMALL_CFG, depth, confidence,
                                                         SMALL_CAM, view=view)
    assert lo.dtype == le.dtype == jnp.float32 and lo.shape == SMALL_CFG.shape
    assert info == ref_info
    assert info.n_too_near > 0 and info.n_no_detection > 0 and info.n_invalid > 0
    for ours, ref in ((lo, ref_lo), (le, ref_le), (lo - le, ref_lo - ref_le)):
        ours = np.asarray(ours, np.float64)
        assert np.allclose(ours, ref, rtol=2e-3, atol=2e-2)


def test_table_interpolation_error_is_small_per_pixel():
    # One pixel per call: each cell's interpolated log-likelihood ratio against the exact one.
    cam = StereoCameraModel(width=1, height=1, focal_px=60.0)
    worst = 0.0
    for lam in np.geomspace(1e-3, 1.0, 29):
        for depth_m in (1.37, 2.9, 6.1, 15.0):
            d = np.array([[depth_m]])
            c = np.array([[lam]])
            lo, le = depth_to_loglik(SMALL_CFG, d, c, cam, view="cyclopean")
            rlo, rle, _ = depth_to_loglik_reference(SMALL_CFG, d, c, cam, view="cyclopean")
            ours = np.asarray(lo - le, np.float64)  # zero outside the pixel's direction
            ref = rlo - rle
            assert np.count_nonzero(rlo) == SMALL_CFG.n_distance
            worst = max(worst, float(np.max(np.abs(ours - ref) / np.maximum(1.0, np.abs(ref)))))
    assert worst < 5e-4


def test_wall_gives_occupied_at_its_distance_empty_in_front_nothing_behind():
    depth = np.full((SMALL_CAM.height, SMALL_CAM.width), 3.0)
    lo, le = depth_to_loglik(SMALL_CFG, depth, camera=SMALL_CAM, view="cyclopean")
    k, i, j = (int(a) for a in SMALL_CFG.cell_index(3.0, 0.0, 0.0))
    posterior = np.asarray(jax.nn.sigmoid(lo[:, i, j] - le[:, i, j]))  # one step, prior 0.5
    assert posterior[k] > 0.99
    assert np.all(posterior[: k - 1] < 0.01)
    assert np.allclose(posterior[k + 2:], 0.5, atol=1e-3)
    # directions no pixel looks along carry no evidence at all
    behind = SMALL_CFG.cell_index(3.0, np.pi, 0.0)[1]
    assert float(jnp.abs(lo[:, int(behind)]).max()) == 0.0
    assert float(jnp.abs(le[:, int(behind)]).max()) == 0.0


def test_reading_beyond_rho_max_is_no_detection_evidence_of_emptiness():
    depth = np.full((SMALL_CAM.height, SMALL_CAM.width), 20.0)
    lo, le, info = depth_to_loglik(SMALL_CFG, depth, camera=SMALL_CAM, view="cyclopean",
                                   return_info=True)
    assert info.n_no_detection == info.n_used == depth.size
    i, j = (int(a) for a in SMALL_CFG.cell_index(5.0, 0.0, 0.0)[1:])
    assert np.all(np.asarray(lo[:, i, j] < le[:, i, j]))


def test_ignored_pixels_are_counted_by_reason():
    cfg = BVMConfig(n_distance=10, rho_min=1.0, rho_max=11.0, d_theta_deg=5, d_phi_deg=5,
                    theta_range_deg=(-10, 10))
    depth = np.full((SMALL_CAM.height, SMALL_CAM.width), 3.0)
    depth[0, 0], depth[0, 1], depth[0, 2], depth[0, 3] = np.nan, np.inf, -1.0, 0.0
    depth[1, 30:34] = 0.5  # in the egocentric gap
    confidence = np.ones_like(depth)
    confidence[2, 30] = 0.0
    confidence[2, 31] = np.nan
    _, _, info = depth_to_loglik(cfg, depth, confidence, SMALL_CAM, return_info=True)
    assert info.n_invalid == 6
    assert info.n_too_near == 4
    u, v = SMALL_CAM.pixel_grid()
    _, theta, _ = SMALL_CAM.spherical_from_depth(np.where(np.isfinite(depth) & (depth > 0),
                                                          depth, 3.0))
    outside = (np.abs(theta) >= np.radians(10)) & np.isfinite(depth) & (depth > 0)
    assert info.n_outside == int(outside.sum())
    assert info.n_used + info.n_ignored == info.n_pixels == depth.size


def test_lower_confidence_gives_weaker_evidence():
    depth = np.full((SMALL_CAM.height, SMALL_CAM.width), 3.0)
    k, i, j = (int(a) for a in SMALL_CFG.cell_index(3.0, 0.0, 0.0))
    strength = []
    for lam in (1.0, 0.3, 0.05):
        lo, le = depth_to_loglik(SMALL_CFG, depth, np.full(depth.shape, lam), SMALL_CAM,
                                 view="cyclopean")
        strength.append(float(lo[k, i, j] - le[k, i, j]))
    assert strength[0] > strength[1] > strength[2] > 0


@dataclass
class _Measurement:
    depth: np.ndarray | None
    disparity: np.ndarray
    confidence: np.ndarray
    camera: StereoCameraModel | None


def test_stereo_measurement_objects_are_accepted_by_duck_typing():
    rng = np.random.default_rng(3)
    disparity = rng.uniform(1.0, 8.0, (SMALL_CAM.height, SMALL_CAM.width))
    disparity[:2] = np.nan
    confidence = rng.uniform(0.2, 1.0, disparity.shape)
    measurement = _Measurement(None, disparity, confidence, SMALL_CAM)
    lo, le, info = depth_to_loglik(SMALL_CFG, measurement, return_info=True)
    depth = SMALL_CAM.depth_from_disparity(disparity)
    lo2, le2, info2 = depth_to_loglik(SMALL_CFG, depth, confidence, SMALL_CAM, return_info=True)
    assert info == info2 and info.n_invalid == 2 * SMALL_CAM.width
    assert np.array_equal(np.asarray(lo), np.asarray(lo2))
    assert np.array_equal(np.asarray(le), np.asarray(le2))


def test_disparity_maps_are_accepted_for_the_left_view():
    rng = np.random.default_rng(4)
    disparity = rng.uniform(0.5, 8.0, (SMALL_CAM.height, SMALL_CAM.width))
    ours = depth_to_loglik(SMALL_CFG, None, None, SMALL_CAM, disparity=disparity)
    via_depth = depth_to_loglik(SMALL_CFG, SMALL_CAM.depth_from_disparity(disparity), None,
                                SMALL_CAM)
    for a, b in zip(ours, via_depth, strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ConfigError, match="left"):
        depth_to_loglik(SMALL_CFG, None, None, SMALL_CAM, disparity=disparity, view="right")
    with pytest.raises(ConfigError, match="not both"):
        depth_to_loglik(SMALL_CFG, disparity, None, SMALL_CAM, disparity=disparity)
    with pytest.raises(ConfigError, match="disparity"):
        depth_to_loglik(SMALL_CFG, None, None, SMALL_CAM)


def test_kernel_composes_inside_jit():
    kernel = make_depth_to_loglik(SMALL_CFG, SMALL_CAM, view="cyclopean")
    depth = jnp.full((SMALL_CAM.height, SMALL_CAM.width), 4.0)
    conf = jnp.ones_like(depth)

    @jax.jit
    def evidence_ratio(d, c):
        lo, le, counts = kernel(d, c)
        return jnp.sum(lo - le), counts[0]

    total, used = evidence_ratio(depth, conf)
    lo, le = depth_to_loglik(SMALL_CFG, np.asarray(depth), np.asarray(conf), SMALL_CAM,
                             view="cyclopean")
    assert int(used) == depth.size
    assert float(total) == pytest.approx(float(jnp.sum(lo - le)), rel=1e-5)



@pytest.mark.parametrize("with_confidence", [True, False])
def test_kernel_is_the_same_jitted_vmapped_and_direct(with_confidence):
    # the kernel's materialisation points (conditionals, see vision._materialise) must be
    # transparent: under an outer jit and under vmap (where a conditional becomes a select)
    kernel = make_depth_to_loglik(SMALL_CFG, SMALL_CAM, view="left",
                                  with_confidence=with_confidence)
    rng = np.random.default_rng(4)
    shape = (2, SMALL_CAM.height, SMALL_CAM.width)
    depth = rng.uniform(1.2, 9.0, shape).astype(np.float32)
    depth[:, :5] = np.nan
    conf = rng.uniform(0.0, 1.0, shape).astype(np.float32)
    direct = [kernel(depth[f], conf[f]) for f in range(2)]
    jitted = jax.jit(lambda d, c: kernel(d, c))(depth[1], conf[1])
    mapped = jax.vmap(kernel)(depth, conf)
    for a, b in zip(direct[1], jitted, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for f in range(2):
        for a, b in zip(direct[f], mapped, strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b)[f], rtol=1e-6, atol=1e-4)

@pytest.mark.parametrize(
    "depth, confidence, kwargs, match",
    [
        (np.ones((4, 4, 2)), None, {}, "2-D"),
        (np.ones((48, 60)), None, {"camera": SMALL_CAM}, "shape"),
        (np.ones((48, 64)), np.ones((48, 60)), {"camera": SMALL_CAM}, "confidence"),
        (np.ones((48, 64)), np.full((48, 64), 1.5), {"camera": SMALL_CAM}, r"\[0, 1\]"),
        (np.ones((48, 64)), None, {"camera": SMALL_CAM, "sigma_min": 0.0}, "sigma_min"),
        (np.ones((48, 64)), None, {"camera": SMALL_CAM, "p_empty": 1.0}, "p_empty"),
        (np.ones((48, 64)), None, {"camera": SMALL_CAM, "view": "top"}, "view"),
    ],
)
def test_depth_to_loglik_rejects_bad_input(depth, confidence, kwargs, match):
    with pytest.raises(ConfigError, match=match):
        depth_to_loglik(SMALL_CFG, depth, confidence, **kwargs)


def test_fast_index_wrap_equals_the_modulo_over_all_atan_angles():
    # the wrapped azimuth index shifts by one period instead of jnp.mod: equal on the angles
    # _fast_atan2 returns (the whole float32 range [-pi, pi], both signed zeros included)
    from impep.models.sensors.vision import _fast_atan2, _fast_index

    rng = np.random.default_rng(9)
    y, x = (jnp.asarray(rng.normal(0.0, 1.0, 200_000), jnp.float32) for _ in range(2))
    edges = jnp.asarray([0.0, -0.0, 1.0, -1.0, 1e-30, -1e-30], jnp.float32)
    y = jnp.concatenate([y, edges, -edges, edges * 0.0])
    x = jnp.concatenate([x, -jnp.ones(6, jnp.float32), -jnp.ones(6, jnp.float32), edges])
    theta = _fast_atan2(y, x)
    cfg = BVMConfig(n_distance=4, rho_min=1.0, rho_max=5.0, d_theta_deg=1, d_phi_deg=2)
    ours = _fast_index(theta, cfg.theta_min, cfg.d_theta, cfg.n_theta, True, 2 * np.pi)
    relative = jnp.mod(theta - cfg.theta_min, 2 * np.pi)
    index = jnp.ceil(relative / cfg.d_theta).astype(jnp.int32) - 1
    expected = jnp.where(index < 0, cfg.n_theta - 1, jnp.minimum(index, cfg.n_theta - 1))
    np.testing.assert_array_equal(np.asarray(ours), np.asarray(expected))
