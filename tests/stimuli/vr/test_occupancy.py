"""Ground-truth occupancy of virtual rooms on BVM grids."""

from __future__ import annotations

import numpy as np
import pytest

from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError
from impep.models.frames import spherical_to_cartesian
from impep.stimuli.vr import HeadPose, ground_truth_occupancy, occupancy_fraction, scene_from_dict

# 40 log-distance cells over the personal space: cells ~0.15 m deep at the box (1.6-1.9 m)
CFG = BVMConfig(n_distance=40, rho_min=1.0, rho_max=2.5, d_theta_deg=2, d_phi_deg=2)
HEAD = HeadPose(position=(0.0, 1.45, 0.0))
BOX_CENTRE = np.array([0.1, 1.45, 1.75])
BOX_HALF = np.array([0.3, 0.2, 0.15])


def _box_scene():
    return scene_from_dict({"objects": [{"name": "box", "shape": "box",
                                         "position": BOX_CENTRE.tolist(),
                                         "size": (2 * BOX_HALF).tolist()}]})


def _cell_volumes(cfg):
    edges = cfg.distance_edges()
    shells = (edges[1:] ** 3 - edges[:-1] ** 3) / 3.0
    bands = np.sin(cfg.phi_edges()[1:]) - np.sin(cfg.phi_edges()[:-1])
    return shells[:, None, None] * cfg.d_theta * bands[None, None, :] * np.ones(
        (1, cfg.n_theta, 1))


def _corners(cfg):
    # the 8 corner points (world, for HEAD) of every cell
    r, t, p = cfg.distance_edges(), cfg.theta_edges(), cfg.phi_edges()
    out = []
    for a in (0, 1):
        for b in (0, 1):
            for c in (0, 1):
                rho = r[a:len(r) - 1 + a][:, None, None]
                theta = t[b:len(t) - 1 + b][None, :, None]
                phi = p[c:len(p) - 1 + c][None, None, :]
                x, y, z = spherical_to_cartesian(rho, theta, phi)
                out.append(np.stack(np.broadcast_arrays(x, y, z), axis=-1) + HEAD.origin)
    return np.stack(out)  # (8, N, n_theta, n_phi, 3)


def test_a_box_fills_exactly_the_cells_it_covers():
    grid = ground_truth_occupancy(_box_scene(), CFG, HEAD, 0.0, include_room=False)
    corners = _corners(CFG)
    inside = np.all(np.abs(corners - BOX_CENTRE) <= BOX_HALF, axis=-1)
    whole = inside.all(axis=0)  # convex box: all 8 corners inside -> the cell is inside
    assert whole.sum() > 20
    assert grid[whole].all()
    # cells whose bounding sphere misses the box stay empty
    centres = corners.mean(axis=0)
    radius = np.max(np.linalg.norm(corners - centres, axis=-1), axis=0)
    gap = np.linalg.norm(np.maximum(np.abs(centres - BOX_CENTRE) - BOX_HALF, 0.0), axis=-1)
    assert not grid[gap > radius].any()
    # the centre of the box is in the cell the BVM geometry says
    rho, theta, phi = np.linalg.norm(BOX_CENTRE - HEAD.origin), np.arctan2(0.1, 1.75), 0.0
    assert grid[CFG.cell_index(rho, theta, phi)]


def test_filled_volume_equals_the_box_volume_and_fractions_threshold():
    fraction = occupancy_fraction(_box_scene(), CFG, HEAD, 0.0, include_room=False, samples=4)
    volume = np.prod(2 * BOX_HALF)
    assert (fraction * _cell_volumes(CFG)).sum() == pytest.approx(volume, rel=0.02)
    half = ground_truth_occupancy(_box_scene(), CFG, HEAD, 0.0, include_room=False,
                                  min_fraction=0.5, samples=4)
    touched = fraction > 0
    assert np.all(touched[half]) and half.sum() < touched.sum()
    assert np.all(fraction[half] > 0.5) and np.all(fraction[touched & ~half] <= 0.5)
    whole = np.all(np.abs(_corners(CFG) - BOX_CENTRE) <= BOX_HALF, axis=-1).all(axis=0)
    np.testing.assert_allclose(fraction[whole], 1.0, atol=1e-9)
    assert 0.0 <= fraction.min() and fraction.max() <= 1.0


def test_occupancy_is_egocentric_a_panned_head_sees_the_object_shifted_in_azimuth():
    scene = scene_from_dict({"objects": [{"name": "ball", "shape": "sphere",
                                          "position": [0.0, 1.45, 1.8], "radius": 0.1}]})
    ahead = ground_truth_occupancy(scene, CFG, HEAD, 0.0, include_room=False)
    panned = ground_truth_occupancy(scene, CFG, HEAD.replace(pan=np.radians(20.0)), 0.0,
                                    include_room=False)
    shift = int(round(20.0 / CFG.d_theta_deg))
    np.testing.assert_array_equal(np.roll(ahead, -shift, axis=1), panned)


def test_the_room_floor_occupies_cells_below_and_objects_can_be_selected():
    scene = scene_from_dict({"people": [{"name": "p", "position": [0.5, 0.0, 1.6]}],
                             "objects": [{"name": "ball", "shape": "sphere",
                                          "position": [-0.5, 1.45, 1.5], "radius": 0.1}]})
    full = ground_truth_occupancy(scene, CFG, HEAD, 0.0)
    down = CFG.cell_index(2.0, 0.0, np.radians(-80.0))  # floor 1.45 m below: rho 1.47 at -80
    assert not full[down]
    floor = CFG.cell_index(1.472, 0.0, np.radians(-80.0))
    assert full[floor]
    only_ball = ground_truth_occupancy(scene, CFG, HEAD, 0.0, objects=["ball"],
                                       include_room=False)
    only_person = ground_truth_occupancy(scene, CFG, HEAD, 0.0, objects=["p"],
                                         include_room=False)
    assert only_ball.any() and only_person.any() and not (only_ball & only_person).any()
    assert np.all(full[only_ball | only_person])
    with pytest.raises(ConfigError, match="no object or person"):
        ground_truth_occupancy(scene, CFG, HEAD, 0.0, objects=["nobody"])
    with pytest.raises(ConfigError, match="samples"):
        occupancy_fraction(scene, CFG, HEAD, 0.0, samples=0)
