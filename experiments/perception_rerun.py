"""Rerun recordings (``.rrd``) of an active-perception run (DESIGN sec. 9).

Written directly with rerun-sdk (``reports.rerun_log`` did not exist when this was written):
per BVM step the timeline ``t`` (simulated or wall seconds of the run) gets

* ``map/occupied``: the cells with ``P(O_C = 1) > 0.7`` (the threshold of Fig. 4.13) as 3-D
  points at their centres in the egocentric frame (X left, Y up, Z forward), coloured by
  probability, logged at every gaze shift and every ``every`` steps;
* ``map/gaze``: an arrow from the head along the gaze direction (neck frame);
* ``levels/<name>``: the scalar time series of the gaze log-posterior at the chosen cell and
  of the head direction;
* ``events``: a text line at every gaze shift naming the dominating level.

Examples
--------
>>> import tempfile, pathlib
>>> from models.bvm import BVMConfig
>>> cfg = BVMConfig(n_distance=2, rho_min=1.0, rho_max=2.0, d_theta_deg=90, d_phi_deg=90)
>>> with tempfile.TemporaryDirectory() as folder:
...     path = pathlib.Path(folder) / "run.rrd"
...     recording = PerceptionRecording(path, cfg)
...     recording.close()
...     path.stat().st_size > 0
True
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from models.bvm import BVMConfig
from models.frames import spherical_to_cartesian

__all__ = ["PerceptionRecording", "OCCUPIED_THRESHOLD"]

#: Cells above this occupancy probability are drawn (Fig. 4.13's "most likely occupied").
OCCUPIED_THRESHOLD = 0.7


class PerceptionRecording:
    """A rerun recording stream saved to ``path`` as the run goes.

    Parameters
    ----------
    path : Path
        The ``.rrd`` file to write.
    cfg : BVMConfig
        The map (for cell centres).
    application : str
        Rerun application id.
    every : int
        Log the occupied cells every ``every`` steps (and at every gaze shift).
    """

    def __init__(self, path: Path, cfg: BVMConfig, *, application: str = "impep",
                 every: int = 10):
        import rerun as rr

        self._rr = rr
        self.cfg = cfg
        self.every = max(1, int(every))
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.stream = rr.RecordingStream(application)
        self.stream.save(str(self.path))
        rho, theta, phi = cfg.cell_centers()
        x, y, z = spherical_to_cartesian(rho, theta, phi)
        self._centres = np.stack([x, y, z], axis=-1).astype(np.float32)
        self.stream.log("map", rr.ViewCoordinates.LUF, static=True)

    def log_step(self, maps, shifted: bool) -> None:
        """Log one step's maps (a :class:`models.perception.PerceptionMaps`)."""
        rr = self._rr
        s = self.stream
        s.set_time("t", duration=float(maps.t))
        s.log("levels/log_posterior", rr.Scalars(float(maps.gaze_value)))
        s.log("levels/head_theta_deg", rr.Scalars(math.degrees(maps.head_direction[0])))
        theta, phi = maps.gaze_neck
        direction = np.array([math.cos(phi) * math.sin(theta), math.sin(phi),
                              math.cos(phi) * math.cos(theta)], np.float32)
        s.log("map/gaze", rr.Arrows3D(origins=[[0.0, 0.0, 0.0]],
                                      vectors=[direction * self.cfg.rho_max]))
        if shifted:
            s.log("events", rr.TextLog(f"gaze shift to ({math.degrees(theta):.1f}, "
                                       f"{math.degrees(phi):.1f}) deg, "
                                       f"dominant: {maps.dominant}"))
        if shifted or maps.step % self.every == 0:
            occupancy = np.asarray(maps.occupancy)
            # cell centres of the neck frame: undo the map's egocentric shift
            d_i, d_j = maps.map_offset
            neck = np.roll(np.roll(occupancy, -d_i, axis=1), -d_j, axis=2)
            keep = neck > OCCUPIED_THRESHOLD
            p = neck[keep]
            colours = np.stack([255 * p, 255 * (1 - p), np.full_like(p, 60)], -1)
            s.log("map/occupied", rr.Points3D(self._centres[keep],
                                              colors=colours.astype(np.uint8), radii=0.01))

    def close(self) -> None:
        """Flush and close the file."""
        self.stream.flush()
        self.stream.disconnect()
