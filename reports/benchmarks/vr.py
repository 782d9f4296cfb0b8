"""``impep bench vr``: virtual-room rendering rates (issue 6) beside a naive per-pixel ray loop.

* stereo pairs (left + right RGB images with ground-truth depth) of the ``two-speakers``
  scenario (a cluttered lab, 24 solids) at 320x240 -- the issue's target is >= 30 stereo
  frames/s -- and at 640x480 (the thesis cameras' 15 Hz is the bar there); beside a per-pixel
  Python loop that intersects every solid with every pixel's ray by the same equations but
  computes only the depth (no texturing or shading, so the ratio understates the gain); the
  metrics are the largest depth difference between the two, in metres, and our CPU time per
  pair (the renderer is single-threaded);
* binaural microphone buffers (50 ms at 44.1 kHz, the thesis's buffer) of the same scene,
  direct sound only and with the six first-order image sources: the target is real time;
* ground-truth occupancy of the scene on the thesis's BVM of Figs 4.14-4.16 (N = 10,
  1 x 2 deg), and one simulated second of the whole IMPEP twin (15 frames, 20 audio buffers,
  100 IMU samples).
"""

from __future__ import annotations

import math

import numpy as np

from impep.models.bvm import BVMConfig
from impep.models.camera import StereoCameraModel
from impep.reports.bench import BenchCase
from impep.reports.benchmarks._timing import cpu_ms
from impep.stimuli.vr import HeadPose, World, camera_frames, load_scenario, render_stereo
from impep.stimuli.vr.occupancy import ground_truth_occupancy
from impep.stimuli.vr.sound import render_ears

__all__ = ["cases"]

GROUP = "vr"
_HEAD = HeadPose(position=(0.0, 1.45, 0.0), pan=math.radians(5.0))


def _naive_depth(world: World, camera: StereoCameraModel, pose: HeadPose, t: float,
                 view: str = "left") -> np.ndarray:
    """Depth map by a per-pixel, per-solid Python loop (same quadric + slab equations)."""
    frame = camera_frames(pose, camera)[view]
    solids = [(p.centre.tolist(), p.rotation.tolist(), p.quadric.tolist(), p.slab.tolist())
              for p in world.primitives(t)]
    room = world.scene.room
    origin = frame.origin.tolist()
    rays_cam = camera.ray_directions(view)
    rays = (rays_cam @ frame.rotation.T).tolist()
    depth = np.empty((camera.height, camera.width))
    for r in range(camera.height):
        for c in range(camera.width):
            d = rays[r][c]
            best = math.inf
            for a in range(3):
                if d[a] > 0:
                    best = min(best, (room.max_corner[a] - origin[a]) / d[a])
                elif d[a] < 0:
                    best = min(best, (room.min_corner[a] - origin[a]) / d[a])
            for centre, rot, q, h in solids:
                oc = [origin[j] - centre[j] for j in range(3)]
                o = [sum(rot[j][k] * oc[j] for j in range(3)) for k in range(3)]
                e = [sum(rot[j][k] * d[j] for j in range(3)) for k in range(3)]
                qa = sum((e[k] * q[k]) ** 2 for k in range(3))
                qb = sum(o[k] * e[k] * q[k] ** 2 for k in range(3))
                qc = sum((o[k] * q[k]) ** 2 for k in range(3)) - 1.0
                disc = qb * qb - qa * qc
                if qa > 0:
                    if disc < 0:
                        continue
                    root = math.sqrt(disc)
                    t_in, t_out = (-qb - root) / qa, (-qb + root) / qa
                elif qc <= 0:
                    t_in, t_out = -math.inf, math.inf
                else:
                    continue
                for k in range(3):
                    if math.isinf(h[k]):
                        continue
                    if e[k] == 0:
                        if abs(o[k]) > h[k]:
                            t_in, t_out = 1.0, 0.0
                        continue
                    t1, t2 = (-h[k] - o[k]) / e[k], (h[k] - o[k]) / e[k]
                    t_in, t_out = max(t_in, min(t1, t2)), min(t_out, max(t1, t2))
                if t_in <= t_out and 0.02 < t_in < best:
                    best = t_in
            depth[r, c] = best * rays_cam[r, c, 2]
    return depth


def _stereo_case(world: World, camera: StereoCameraModel, *, naive: bool) -> BenchCase:
    size = f"{camera.width}x{camera.height}"

    def ours():
        return render_stereo(world, _HEAD, 0.5, camera)

    def metrics():
        pair = ours()
        out = {"frames_per_s_target": 30.0 if camera.width <= 320 else 15.0,
               "labelled_objects": float(len(np.unique(pair.left_view.labels))),
               "cpu_ms_ours": cpu_ms(ours, 5)}
        if naive:
            diff = np.abs(_naive_depth(world, camera, _HEAD, 0.5) - pair.depth_left)
            out["max_abs_depth_diff_m"] = float(np.max(diff))
            out["pixels_within_1mm"] = float(np.mean(diff < 1e-3))
        return out

    return BenchCase(
        f"stereo pair {size} (two-speakers, 24 solids)", GROUP, run=ours,
        reference=(lambda: [_naive_depth(world, camera, _HEAD, 0.5, v)
                            for v in ("left", "right")]) if naive else None,
        reference_label="per-pixel Python ray loop, depth only (same equations)" if naive
        else "",
        unit_label=f"{size} stereo pair", metrics=metrics,
        target_ms=1000 / 30 if camera.width <= 320 else 1000 / 15,
        notes="RGB left+right with depth and labels; target 30 frames/s at 320x240 (issue 6), "
              "15 Hz (thesis cameras) at 640x480",
        params={"width": camera.width, "height": camera.height, "focal_px": camera.focal_px})


def cases(quick: bool) -> list[BenchCase]:
    """The virtual-room benchmark cases (smaller problems when ``quick``)."""
    scene = load_scenario("two-speakers")
    world = World(scene)
    out: list[BenchCase] = []
    small = StereoCameraModel(width=160, height=120, focal_px=150.0)
    qvga = StereoCameraModel(width=320, height=240, focal_px=300.0)
    vga = StereoCameraModel(width=640, height=480, focal_px=600.0)
    if quick:
        out.append(_stereo_case(world, small, naive=True))
        out.append(_stereo_case(world, qvga, naive=False))
    else:
        out.append(_stereo_case(world, qvga, naive=True))
    out.append(_stereo_case(world, vga, naive=False))

    fs, n = 44100.0, 2205
    for reflections in (False, True):
        label = "with first-order reflections" if reflections else "direct sound"

        def buffer(reflections=reflections):
            return render_ears(world, _HEAD, 2.0, n, fs, reflections=reflections)

        out.append(BenchCase(
            f"binaural 50 ms buffer @ 44.1 kHz, two talkers, {label}", GROUP, run=buffer,
            unit_label="50 ms buffer", target_ms=50.0,
            metrics=lambda buffer=buffer: {"rms_left": float(np.sqrt(np.mean(
                buffer()[:, 0].astype(float) ** 2)))},
            notes="target: real time (one 50 ms buffer within 50 ms)",
            params={"sources": len(scene.sources), "images_per_source": 6 if reflections
                    else 0}))

    cfg = BVMConfig(n_distance=10, rho_min=1.0, rho_max=2.5, d_theta_deg=1, d_phi_deg=2)
    out.append(BenchCase(
        "ground-truth occupancy N=10, 1x2 deg (324,000 cells)", GROUP,
        run=lambda: ground_truth_occupancy(world, cfg, _HEAD, 0.5),
        unit_label="map", metrics=lambda: {"occupied_cells": float(
            ground_truth_occupancy(world, cfg, _HEAD, 0.5).sum())},
        notes="objects and room surfaces, 3 x 3 rays per cell"))

    def simulated_second():
        from impep.hardware.sim import SimulatedHead

        sim = SimulatedHead(world, camera=small)
        sim.head.command(math.radians(22.0), 0.0)
        while sim.now() < 1.0 - 1e-9:
            _, kind = sim.next_event()
            if kind == "camera":
                sim.cameras.grab(0.0)
            elif kind == "audio":
                sim.microphones.read(0.0)
            else:
                sim.imu.read(0.0)
        return sim

    out.append(BenchCase(
        "simulated IMPEP, 1 s (15 frames 160x120, 20 audio buffers, 100 IMU samples)", GROUP,
        run=simulated_second, unit_label="simulated second", target_ms=1000.0,
        notes="target: faster than real time; a 22 deg gaze shift during the second",
        warmup=simulated_second))
    return out
