"""Virtual rooms: one world for human free-viewing trials and simulated IMPEP runs.

Thesis sec. 6.2.1 (Figs 6.1-6.2) presents people with synthetic, stereoscopic-binaural rooms
whose viewpoint follows their head and eyes; ch. 4-5 run the IMPEP head in rooms with
speakers. Here one scene drives both, so a robot and a person see and hear the same world.

Layout
------
:mod:`~impep.stimuli.vr.scene`
    The validated scene schema (pydantic) and :func:`load_scene` for TOML files.
:mod:`~impep.stimuli.vr.scenarios`
    The thesis's named scenarios (:func:`scenario_names`, :func:`load_scenario`).
:mod:`~impep.stimuli.vr.pose`
    Head, eye and camera poses (:class:`HeadPose`, :func:`camera_frames`).
:mod:`~impep.stimuli.vr.motion`
    Trajectories (waypoints at a speed) and where things are at time t.
:mod:`~impep.stimuli.vr.world`
    A scene compiled for evaluation: solids, labels, people's bodies, source positions.
:mod:`~impep.stimuli.vr.primitives`
    Convex solids with analytic ray intervals (shared by rendering and occupancy).
:mod:`~impep.stimuli.vr.textures`
    Procedural textures and the face texture.
:mod:`~impep.stimuli.vr.render`
    Textured stereo pairs with ground-truth depth (:func:`render_stereo`).
:mod:`~impep.stimuli.vr.sound`
    Binaural microphone signals (:func:`render_ears`).
:mod:`~impep.stimuli.vr.imu`
    Gyro, accelerometer and magnetometer readings from a head trajectory.
:mod:`~impep.stimuli.vr.occupancy`
    Ground-truth occupancy on a BVM grid (:func:`ground_truth_occupancy`).

Examples
--------
>>> from impep.models.camera import StereoCameraModel
>>> scene = load_scenario("two-speakers")
>>> pair = render_stereo(scene, HeadPose(position=(0.0, 1.45, 0.0)), 0.0,
...                      StereoCameraModel(width=80, height=60, focal_px=75.0))
>>> pair.left.shape
(60, 80, 3)
"""

from .imu import ImuNoise, ideal_imu, imu_from_poses
from .motion import Path
from .occupancy import ground_truth_occupancy, occupancy_fraction
from .pose import CameraFrame, HeadPose, camera_frames
from .render import (
    Lighting,
    StereoRender,
    ViewRender,
    add_sensor_noise,
    motion_blur,
    render_stereo,
    render_view,
    render_views,
)
from .scenarios import load_scenario, scenario_names
from .scene import Scene, load_scene, scene_from_dict
from .sound import render_ears, source_signal
from .world import World

__all__ = [
    "CameraFrame",
    "HeadPose",
    "ImuNoise",
    "Lighting",
    "Path",
    "Scene",
    "StereoRender",
    "ViewRender",
    "World",
    "add_sensor_noise",
    "camera_frames",
    "ground_truth_occupancy",
    "ideal_imu",
    "imu_from_poses",
    "load_scenario",
    "load_scene",
    "motion_blur",
    "occupancy_fraction",
    "render_ears",
    "render_stereo",
    "render_view",
    "render_views",
    "scenario_names",
    "scene_from_dict",
    "source_signal",
]
