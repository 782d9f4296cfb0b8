"""``impep import eyetracking``: vendors' logs in, BIDS eye-tracking out, read back by load_dataset.

Fixtures are written here in the vendors' documented formats (EyeLink EDF2ASC text, Tobii Pro
Lab data export, Pupil Player and Pupil Cloud exports); eyelinkio's shipped EDF recordings are
read when eyelinkio is installed. Every test compares what load_dataset reads back with what
the fixture holds, sample by sample and event by event.
"""

from __future__ import annotations

import gzip
import json
import math
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from impep.analysis.eyetrackers import read_tracker_log
from impep.analysis.load import load_dataset
from impep.experiments.cli import main
from impep.experiments.eyetracking_import import ScreenOptions, import_tracker_log
from impep.models.errors import ConfigError, DataError

NAN = math.nan
SCREEN = ["--screen-width-cm", "53.1", "--screen-distance-cm", "60"]


# ----------------------------------------------------------------------------- ASC fixtures
def _v(value: float, fmt: str = "{:7.1f}") -> str:
    return "   ." if math.isnan(value) else fmt.format(value)


def write_asc(path: Path, *, rate: int, eyes: tuple[str, ...], n: int, start: int = 2095866,
              blocks: int = 1, velocity: bool = False, unknown: bool = True, seed: int = 1):
    """An EDF2ASC file and what it holds: times, per-eye x/y/pupil, events."""
    rng = np.random.default_rng(seed)
    step = 1000 / rate  # ms; 0.5 at 2000 Hz (EDF2ASC then writes times such as 2095866.5)

    def ts(value: float) -> str:
        return str(int(value)) if float(value).is_integer() else f"{value:.1f}"
    letters = {"left": "L", "right": "R"}
    eyes_words = "\t".join(e.upper() for e in eyes)
    lines = [
        "** CONVERTED FROM D:\\DATA\\S01.EDF using edfapi 4.2.1197.0 Linux Sep 27 2024",
        "** DATE: Tue Mar 14 14:03:21 2023",
        "** TYPE: EDF_FILE BINARY EVENT SAMPLE TAGGED",
        "** VERSION: EYELINK II 1",
        "** SOURCE: EYELINK CL",
        "** EYELINK II CL v6.12 Feb  1 2018 (EyeLink Portable Duo)",
        "** CAMERA: EyeLink USBCAM Version 1.01",
        "** SERIAL NUMBER: CLU-DAB50",
        "** CAMERA_CONFIG: DAB50200.SCD",
        "**",
        "",
        f"MSG\t{start - 100} DISPLAY_COORDS 0 0 1919 1079",
        f"MSG\t{start - 100} RECCFG CR {rate} 2 1 {''.join(letters[e] for e in eyes)}",
        f"MSG\t{start - 100} ELCLCFG BTABLER",
        f"MSG\t{start - 99} GAZE_COORDS 0.00 0.00 1919.00 1079.00",
    ]
    times: list[float] = []
    data = {e: ([], [], []) for e in eyes}
    vel = {e: ([], []) for e in eyes}
    events = []  # (onset, duration, type, eye, x, y)
    messages = []  # (onset, text)
    inputs = []
    t = float(start)
    for block in range(blocks):
        lines += [f"START\t{ts(t)} \t{eyes_words}\tSAMPLES\tEVENTS",
                  "PRESCALER\t1", "VPRESCALER\t1", "PUPIL\tAREA",
                  f"EVENTS\tGAZE\t{eyes_words}\tRATE\t{rate:.2f}\tTRACKING\tCR\tFILTER\t2",
                  f"SAMPLES\tGAZE\t{eyes_words}{chr(9) + 'VEL' if velocity else ''}\tRATE\t"
                  f"{rate:.2f}\tTRACKING\tCR\tFILTER\t2\tINPUT"]
        fix_start = t
        for k in range(n):
            if k == n // 3:
                text = f"TRIALID {block + 1}"
                lines.append(f"MSG\t{ts(t)} {text}")
                messages.append((t, text))
                lines.append(f"INPUT\t{ts(t)}\t{block + 1}")
                inputs.append((t, f"INPUT {ts(t)} {block + 1}"))
            if unknown and k == n // 2:
                lines.append(f"VFRAME {k}\t0\t0")
            fields = [ts(t)]
            for e in eyes:
                blink = (e == "left" or len(eyes) == 1) and n // 2 <= k < n // 2 + 5
                if blink or (k % 97 == 13):
                    x = y = NAN
                    pupil = 0.0
                else:
                    x = round(float(rng.uniform(0, 1919)), 1)
                    y = round(float(rng.uniform(0, 1079)), 1)
                    pupil = float(rng.integers(800, 1500))
                data[e][0].append(x)
                data[e][1].append(y)
                data[e][2].append(pupil)
                fields += [_v(x), _v(y), f"{pupil:7.1f}"]
            if velocity:
                for e in eyes:
                    xv = round(float(rng.uniform(-50, 50)), 1)
                    yv = NAN if k % 50 == 7 else round(float(rng.uniform(-50, 50)), 1)
                    vel[e][0].append(xv)
                    vel[e][1].append(yv)
                    fields += [_v(xv), _v(yv)]
            fields.append(f"{block + 1:5d}")  # INPUT
            fields.append("....." if len(eyes) == 2 else "...")
            lines.append("\t".join(fields))
            times.append(t)
            if k == n // 4:  # a fixation then a saccade on every eye
                for e in eyes:
                    x, y = 954.9, 539.9 + block
                    lines.append(f"SFIX {letters[e]}   {ts(fix_start)}")
                    lines.append(f"EFIX {letters[e]}   {ts(fix_start)}\t{ts(t)}\t"
                                 f"{ts(t - fix_start + step)}\t{x:7.1f}\t{y:7.1f}\t   1174")
                    events.append((fix_start, t - fix_start + step, "fixation", e, x, y))
            if k == n // 4 + 10:
                for e in eyes:
                    s0 = t - 9 * step
                    lines.append(f"SSACC {letters[e]}  {ts(s0)}")
                    lines.append(f"ESACC {letters[e]}  {ts(s0)}\t{ts(t)}\t{ts(t - s0 + step)}"
                                 "\t  955.4\t  540.4\t  770.8\t  528.6\t   5.98\t    132")
                    events.append((s0, t - s0 + step, "saccade", e, None, None))
            if k == n // 2 + 4:
                blinkers = ("left",) if len(eyes) == 2 else eyes
                for e in blinkers:
                    b0 = t - 4 * step
                    lines.append(f"SBLINK {letters[e]} {ts(b0)}")
                    lines.append(f"EBLINK {letters[e]} {ts(b0)}\t{ts(t)}\t{ts(t - b0 + step)}")
                    events.append((b0, t - b0 + step, "blink", e, None, None))
            t += step
        lines.append(f"END\t{ts(t - step)} \tSAMPLES\tEVENTS\tRES\t  38.54\t  31.12")
        t += 5000  # a pause between blocks
    path.write_text("\n".join(lines) + "\n")
    return {"times": np.asarray(times, float), "data": data, "vel": vel, "events": events,
            "messages": messages, "inputs": inputs}


def _physioevents(root: Path, label: str = "eye1", run: int = 1, task: str = "freeview"):
    path = next(root.glob(f"sub-01/ses-1/beh/*_task-{task}_run-{run}_recording-{label}"
                          "_physioevents.tsv.gz"))
    rows = [line.split("\t") for line in gzip.decompress(path.read_bytes()).decode()
            .splitlines()]
    return rows


def _sidecar(root: Path, label: str = "eye1", run: int = 1, suffix: str = "physio"):
    path = next(root.glob(f"sub-01/ses-1/beh/*_run-{run}_recording-{label}_{suffix}.json"))
    return json.loads(path.read_text())


def _cli(args, capsys):
    status = main(args)
    out, err = capsys.readouterr()
    return status, out, err


def _import(src, fmt, root, capsys, *extra, run=1):
    status, out, err = _cli(["import", "eyetracking", str(src), "--format", fmt, "--data",
                             str(root), "--participant", "01", "--task", "freeview", "--run",
                             str(run), *extra], capsys)
    assert status == 0, err
    return out


def _gaze(dataset, label: str, run: int = 1):
    gaze = dataset.gaze
    return gaze[(gaze["recording"] == label) & (gaze["run"] == run)].reset_index(drop=True)


def test_monocular_500_hz_asc_round_trips_every_sample_and_event(tmp_path, capsys):
    src = tmp_path / "s01.asc"
    want = write_asc(src, rate=500, eyes=("left",), n=400)
    root = tmp_path / "data"
    out = _import(src, "eyelink-asc", root, capsys, *SCREEN)
    assert "eye1 (left): 400 samples, 9 n/a" in out
    assert "unknown lines: 1 (VFRAME x1 (first at line" in out
    dataset = load_dataset(root)
    gaze = _gaze(dataset, "eye1")
    assert len(gaze) == 400
    np.testing.assert_array_equal(gaze["timestamp"].to_numpy(), want["times"])
    x, y, pupil = want["data"]["left"]
    np.testing.assert_array_equal(gaze["x_coordinate"].to_numpy(), x)
    np.testing.assert_array_equal(gaze["y_coordinate"].to_numpy(), y)
    np.testing.assert_array_equal(gaze["pupil_size"].to_numpy(), pupil)
    np.testing.assert_array_equal(gaze["time_s"].to_numpy(),
                                  (want["times"] - want["times"][0]) * 1e-3)
    sidecar = _sidecar(root)
    assert sidecar["SamplingFrequency"] == 500.0
    assert sidecar["RecordedEye"] == "left"
    assert sidecar["PhysioType"] == "eyetrack"
    assert sidecar["ScreenResolution"] == [1920, 1080]  # DISPLAY_COORDS 0 0 1919 1079
    assert sidecar["ScreenDistance"] == 0.6
    assert sidecar["ScreenSize"] == pytest.approx([0.531, 0.531 * 1080 / 1920])
    assert sidecar["Manufacturer"] == "SR Research"
    assert sidecar["ManufacturersModelName"] == "EyeLink USBCAM Version 1.01"
    assert "EYELINK II CL v6.12" in sidecar["SoftwareVersions"]
    assert sidecar["DeviceSerialNumber"] == "CLU-DAB50"
    assert sidecar["timestamp"]["Units"] == "ms"
    assert sidecar["ImportedFrom"]["UnknownLines"]["ByFirstWord"] == {"VFRAME": 1}
    assert dataset.recordings[0].pixels_per_degree is not None
    rows = _physioevents(root)
    detected = [(float(r[0]), float(r[1]), r[2]) for r in rows
                if r[2] in ("fixation", "saccade", "blink")]
    assert detected == [(e[0], e[1], e[2]) for e in want["events"]]
    messages = [(float(r[0]), r[3]) for r in rows if r[2] == "message"]
    assert [m for m in messages if m[1].startswith("TRIALID")] == want["messages"]
    assert len(messages) == 4 + len(want["messages"])  # DISPLAY, RECCFG, ELCLCFG, GAZE_COORDS
    assert [(float(r[0]), r[3]) for r in rows if r[2] == "input"] == want["inputs"]
    fixations = dataset.fixations
    assert fixations["source"].tolist() == ["physioevents"]
    fixation = want["events"][0]
    assert fixations["onset"].tolist() == [(fixation[0] - want["times"][0]) * 1e-3]
    assert fixations["duration"].tolist() == [fixation[1] * 1e-3]
    assert (fixations["x"].tolist(), fixations["y"].tolist()) == ([954.9], [539.9])


def test_binocular_1000_hz_asc_gives_one_recording_per_eye(tmp_path, capsys):
    src = tmp_path / "s02.asc"
    want = write_asc(src, rate=1000, eyes=("left", "right"), n=600, blocks=2, velocity=True)
    root = tmp_path / "data"
    out = _import(src, "eyelink-asc", root, capsys, *SCREEN, "--clock-offset-s", "-2000.5")
    assert "eye1 (left): 1200 samples" in out and "eye2 (right): 1200 samples" in out
    dataset = load_dataset(root)
    for label, eye in (("eye1", "left"), ("eye2", "right")):
        gaze = _gaze(dataset, label)
        x, y, pupil = want["data"][eye]
        np.testing.assert_array_equal(gaze["timestamp"].to_numpy(), want["times"])
        np.testing.assert_array_equal(gaze["x_coordinate"].to_numpy(), x)
        np.testing.assert_array_equal(gaze["y_coordinate"].to_numpy(), y)
        np.testing.assert_array_equal(gaze["pupil_size"].to_numpy(), pupil)
        np.testing.assert_array_equal(gaze["x_velocity"].to_numpy(), want["vel"][eye][0])
        np.testing.assert_array_equal(gaze["y_velocity"].to_numpy(), want["vel"][eye][1])
        np.testing.assert_array_equal(gaze["input_port"].to_numpy(),
                                      np.repeat([1.0, 2.0], 600))
        sidecar = _sidecar(root, label)
        assert sidecar["RecordedEye"] == eye
        assert sidecar["SamplingFrequency"] == 1000.0
        assert sidecar["StartTime"] == pytest.approx(want["times"][0] * 1e-3 - 2000.5)
        assert sidecar["ImportedFrom"]["ClockOffset"]["OffsetS"] == -2000.5
        # the session clock: tracker time in s + offset, for every sample
        np.testing.assert_allclose(gaze["time_s"].to_numpy(),
                                   want["times"] * 1e-3 - 2000.5, rtol=0, atol=1e-9)
        rows = _physioevents(root, label)
        detected = [(float(r[0]), float(r[1]), r[2]) for r in rows
                    if r[2] in ("fixation", "saccade", "blink")]
        assert detected == [(e[0], e[1], e[2]) for e in want["events"] if e[3] == eye]
        # messages are written into both eyes' files
        assert [(float(r[0]), r[3]) for r in rows if r[3].startswith("TRIALID")] \
            == want["messages"]
    blinks = [e for e in want["events"] if e[2] == "blink"]
    assert len(blinks) == 2 and {e[3] for e in blinks} == {"left"}
    # per block: the 5 blink samples, and k % 97 == 13 (7 samples, k = 304 among the blink's)
    assert np.isnan(_gaze(dataset, "eye1")["x_coordinate"]).sum() == 2 * (5 + 7 - 1)
    assert len(dataset.fixations) == 4  # two blocks x two eyes


@pytest.mark.parametrize("rate", [250, 2000])
def test_asc_at_250_and_2000_hz(rate, tmp_path, capsys):
    src = tmp_path / f"r{rate}.asc"
    want = write_asc(src, rate=rate, eyes=("right",), n=240)
    root = tmp_path / "data"
    _import(src, "eyelink-asc", root, capsys, *SCREEN)
    gaze = _gaze(load_dataset(root), "eye1")
    np.testing.assert_array_equal(gaze["timestamp"].to_numpy(), want["times"])
    np.testing.assert_array_equal(gaze["x_coordinate"].to_numpy(), want["data"]["right"][0])
    assert _sidecar(root)["SamplingFrequency"] == float(rate)
    assert _sidecar(root)["RecordedEye"] == "right"
    if rate == 2000:
        assert want["times"][1] - want["times"][0] == 0.5
    rows = _physioevents(root)
    assert [(float(r[0]), float(r[1]), r[2]) for r in rows if r[2] in ("fixation", "saccade",
                                                                         "blink")] \
        == [(e[0], e[1], e[2]) for e in want["events"]]


def test_asc_sampling_rate_change_mid_block_is_refused_with_file_and_line(tmp_path, capsys):
    src = tmp_path / "bad.asc"
    write_asc(src, rate=500, eyes=("left",), n=50)
    lines = src.read_text().splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("2095900"))
    lines.insert(at, "SAMPLES\tGAZE\tLEFT\tRATE\t1000.00\tTRACKING\tCR\tFILTER\t2\tINPUT")
    src.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError) as caught:
        read_tracker_log(src, "eyelink-asc")
    assert caught.value.path == str(src) and caught.value.line == at + 1
    assert "RATE 1000 Hz differs from 500 Hz" in str(caught.value)
    status, out, err = _cli(["import", "eyetracking", str(src), "--format", "eyelink-asc",
                             "--data", str(tmp_path / "d"), "--participant", "01", "--task",
                             "freeview", "--run", "1", *SCREEN], capsys)
    assert status == 2 and out == ""
    assert err.count("\n") == 1 and f"{src}:{at + 1}: " in err and "Traceback" not in err
    assert not (tmp_path / "d").exists()  # nothing written


def test_truncated_asc_is_refused_with_file_and_line(tmp_path, capsys):
    src = tmp_path / "cut.asc"
    write_asc(src, rate=500, eyes=("left", "right"), n=100)
    text = src.read_text()
    cut = text[:text.index("\n2096000\t") + 12]  # inside a sample line
    src.write_text(cut)
    with pytest.raises(DataError) as caught:
        read_tracker_log(src, "eyelink-asc")
    assert caught.value.line == cut.count("\n") + 1
    assert "sample has 2 fields, the SAMPLES line (line 21) announces 8" in str(caught.value)
    src.write_text(text[:text.index("END\t")])  # whole lines, but no END
    with pytest.raises(DataError, match="ends inside the recording block that starts at "
                                        r"line 16 \(no END line\): truncated"):
        read_tracker_log(src, "eyelink-asc")
    status, _, err = _cli(["import", "eyetracking", str(src), "--format", "eyelink-asc",
                           "--data", str(tmp_path / "d"), "--participant", "01", "--task",
                           "freeview", "--run", "1", *SCREEN], capsys)
    assert status == 2 and err.count("\n") == 1 and f"{src}:" in err


def test_missing_screen_distance_and_mismatched_geometry_are_refused(tmp_path, capsys):
    src = tmp_path / "s01.asc"
    write_asc(src, rate=500, eyes=("left",), n=50)
    log = read_tracker_log(src, "eyelink-asc")
    with pytest.raises(ConfigError, match=r"ScreenDistance is missing: give "
                                          r"--screen-distance-cm"):
        import_tracker_log(log, tmp_path / "d", "01", "1", "freeview", 1,
                           screen=ScreenOptions(width_cm=53.1))
    with pytest.raises(ConfigError, match=r"ScreenSize is missing: give --screen-width-cm"):
        import_tracker_log(log, tmp_path / "d", "01", "1", "freeview", 1,
                           screen=ScreenOptions(distance_cm=60))
    with pytest.raises(ConfigError, match=r"mismatched screen geometry: s01.asc line 12 "
                                          r"\(DISPLAY_COORDS\) gives ScreenResolution "
                                          r"1920x1080 but --screen-resolution is 1280x1024"):
        import_tracker_log(log, tmp_path / "d", "01", "1", "freeview", 1,
                           screen=ScreenOptions(53.1, None, 60, (1280, 1024)))
    with pytest.raises(ConfigError, match=r"mismatched screen geometry: --screen-width-cm "
                                          r"53.1 x --screen-height-cm 40 is 1.328:1 but the "
                                          r"ScreenResolution 1920x1080 \(s01.asc line 12 "
                                          r"\(DISPLAY_COORDS\)\) is 1.778:1"):
        import_tracker_log(log, tmp_path / "d", "01", "1", "freeview", 1,
                           screen=ScreenOptions(53.1, 40, 60))
    assert not (tmp_path / "d").exists()
    bare = tmp_path / "bare.asc"
    bare.write_text("".join(line + "\n" for line in src.read_text().splitlines()
                            if "_COORDS" not in line))
    with pytest.raises(ConfigError, match=r"ScreenResolution is missing: bare.asc does not "
                                          r"give it; give --screen-resolution"):
        import_tracker_log(read_tracker_log(bare, "eyelink-asc"), tmp_path / "d", "01", "1",
                           "freeview", 1, screen=ScreenOptions(53.1, None, 60))
    status, out, err = _cli(["import", "eyetracking", str(src), "--format", "eyelink-asc",
                             "--data", str(tmp_path / "d"), "--participant", "01", "--task",
                             "freeview", "--run", "1", "--screen-width-cm", "53"], capsys)
    assert status == 2 and err.count("\n") == 1 and "--screen-distance-cm" in err
    text = src.read_text().replace("GAZE_COORDS 0.00 0.00 1919.00 1079.00",
                                   "GAZE_COORDS 0.00 0.00 1279.00 1023.00")
    src.write_text(text)
    with pytest.raises(DataError) as caught:
        read_tracker_log(src, "eyelink-asc")
    assert caught.value.line == 15
    assert "GAZE_COORDS 1280x1024 (line 15) differs from DISPLAY_COORDS 1920x1080 (line 12)" \
        in str(caught.value)


def test_an_existing_run_is_never_overwritten(tmp_path, capsys):
    src = tmp_path / "s01.asc"
    write_asc(src, rate=500, eyes=("left",), n=30)
    root = tmp_path / "data"
    _import(src, "eyelink-asc", root, capsys, *SCREEN)
    before = {p: p.read_bytes() for p in root.rglob("*_physio*")}
    status, _, err = _cli(["import", "eyetracking", str(src), "--format", "eyelink-asc",
                           "--data", str(root), "--participant", "01", "--task", "freeview",
                           "--run", "1", *SCREEN], capsys)
    assert status == 2 and "already exists" in err
    assert {p: p.read_bytes() for p in root.rglob("*_physio*")} == before


# ---------------------------------------------------------------------------- Tobii Pro Lab
TOBII_HEADER = [
    "Recording timestamp [μs]", "Computer timestamp [μs]", "Sensor", "Project name",
    "Export date", "Participant name", "Recording name", "Recording date",
    "Recording start time", "Recording duration [ms]", "Timeline name",
    "Recording Fixation filter name", "Recording software version",
    "Recording resolution height", "Recording resolution width", "Recording monitor latency",
    "Eyetracker timestamp [μs]", "Event", "Event value", "Gaze point X [DACS px]",
    "Gaze point Y [DACS px]", "Gaze point left X [DACS px]", "Gaze point left Y [DACS px]",
    "Gaze point right X [DACS px]", "Gaze point right Y [DACS px]",
    "Pupil diameter left [mm]", "Pupil diameter right [mm]", "Validity left",
    "Validity right", "Eye movement type", "Gaze event duration [ms]",
    "Eye movement type index", "Fixation point X [DACS px]", "Fixation point Y [DACS px]",
]


def write_tobii(path: Path, n: int = 120):
    """A Tobii Pro Lab data export at 600 Hz (rows: samples, events)."""
    rng = np.random.default_rng(3)
    rows, times = [], []
    left, right = ([], [], []), ([], [], [])
    fixations, saccades, messages = [], [], []
    common = {"Project name": "Lab", "Export date": "2024-05-02", "Participant name": "P01",
              "Recording name": "Recording1", "Recording date": "2024-05-02",
              "Recording start time": "10:01:02.123", "Recording duration [ms]": "200",
              "Timeline name": "Timeline1", "Recording Fixation filter name": "Tobii I-VT "
              "(Fixation)", "Recording software version": "1.217.47150",
              "Recording resolution height": "1080", "Recording resolution width": "1920",
              "Recording monitor latency": "10.00"}

    def row(**cells):
        out = dict(common)
        out.update(cells)
        rows.append("\t".join(out.get(name, "") for name in TOBII_HEADER))

    stamp = 1_000_000
    row(**{"Recording timestamp [μs]": str(stamp - 300), "Event": "RecordingStart"})
    messages.append((stamp - 300, "RecordingStart"))
    kinds = [("Fixation", 40), ("Saccade", 8), ("EyesNotFound", 6), ("Fixation", 66)]
    index = {"Fixation": 0, "Saccade": 0, "EyesNotFound": 0}
    k = 0
    for kind, length in kinds:
        index[kind] += 1
        onset = stamp + int(round(k * 1e6 / 600))
        duration_ms = round(length * 1000 / 600, 3)
        fx, fy = (round(float(rng.uniform(0, 1919))), round(float(rng.uniform(0, 1079))))
        if kind == "Fixation":
            fixations.append((onset, int(round(duration_ms * 1000)), fx, fy))
        elif kind == "Saccade":
            saccades.append((onset, int(round(duration_ms * 1000))))
        for _ in range(length):
            t = stamp + int(round(k * 1e6 / 600))
            if k == 50:
                row(**{"Recording timestamp [μs]": str(t), "Event": "ImageStimulusStart",
                       "Event value": "office"})
                messages.append((t, "ImageStimulusStart office"))
            lost = kind == "EyesNotFound"
            half = k % 31 == 5  # the right eye lost alone
            cells = {"Recording timestamp [μs]": str(t), "Sensor": "Eye Tracker",
                     "Computer timestamp [μs]": str(t + 77_000_000),
                     "Eyetracker timestamp [μs]": str(t + 5_000_000_000),
                     "Eye movement type": kind, "Gaze event duration [ms]": f"{duration_ms}",
                     "Eye movement type index": str(index[kind])}
            if kind == "Fixation":
                cells["Fixation point X [DACS px]"] = str(fx)
                cells["Fixation point Y [DACS px]"] = str(fy)
            for eye, store, bad in (("left", left, lost), ("right", right, lost or half)):
                if bad:
                    cells[f"Validity {eye}"] = "Invalid"
                    store[0].append(NAN)
                    store[1].append(NAN)
                    store[2].append(NAN)
                else:
                    x, y = round(float(rng.uniform(0, 1919))), round(float(rng.uniform(0, 1079)))
                    p = round(float(rng.uniform(2, 5)), 3)
                    cells[f"Validity {eye}"] = "Valid"
                    cells[f"Gaze point {eye} X [DACS px]"] = str(x)
                    cells[f"Gaze point {eye} Y [DACS px]"] = str(y)
                    cells[f"Pupil diameter {eye} [mm]"] = f"{p}"
                    store[0].append(float(x))
                    store[1].append(float(y))
                    store[2].append(p)
            row(**cells)
            times.append(t)
            k += 1
    path.write_text("\t".join(TOBII_HEADER) + "\n" + "\n".join(rows) + "\n", encoding="utf-8")
    return {"times": np.asarray(times, float), "left": left, "right": right,
            "fixations": fixations, "saccades": saccades, "messages": messages}


def test_tobii_pro_lab_tsv_round_trips(tmp_path, capsys):
    src = tmp_path / "Lab_Recording1.tsv"
    want = write_tobii(src)
    root = tmp_path / "data"
    out = _import(src, "tobii-tsv", root, capsys, *SCREEN)
    assert "eye1 (left): 120 samples, 6 n/a" in out
    dataset = load_dataset(root)
    for label, eye in (("eye1", "left"), ("eye2", "right")):
        gaze = _gaze(dataset, label)
        np.testing.assert_array_equal(gaze["timestamp"].to_numpy(), want["times"])
        for column, values in zip(("x_coordinate", "y_coordinate", "pupil_size"), want[eye],
                                  strict=True):
            np.testing.assert_array_equal(gaze[column].to_numpy(), values)
        sidecar = _sidecar(root, label)
        assert sidecar["RecordedEye"] == eye and sidecar["SamplingFrequency"] == 600.0
        assert sidecar["timestamp"]["Units"] == "us"
        assert sidecar["ScreenResolution"] == [1920, 1080]
        assert sidecar["SoftwareVersions"] == "Tobii Pro Lab 1.217.47150"
        rows = _physioevents(root, label)
        assert [(int(r[0]), int(r[1]), int(r[4]), int(r[5])) for r in rows
                if r[2] == "fixation"] == want["fixations"]
        assert [(int(r[0]), int(r[1])) for r in rows if r[2] == "saccade"] == want["saccades"]
        assert [(int(r[0]), r[3]) for r in rows if r[2] == "message"] == want["messages"]
        assert [r[2] for r in rows].count("eyes-not-found") == 1
    assert np.isnan(_gaze(dataset, "eye2")["x_coordinate"]).sum() == 6 + 4  # k = 5, 36, 67, 98
    with pytest.raises(ConfigError, match="mismatched screen geometry"):
        import_tracker_log(read_tracker_log(src, "tobii-tsv"), tmp_path / "e", "01", "1",
                           "freeview", 1, screen=ScreenOptions(53, None, 60, (1024, 768)))


def test_tobii_export_without_units_in_its_header(tmp_path, capsys):
    """Older Pro Lab versions write ``Recording timestamp`` (μs) and ``Gaze point X`` without
    units; the timestamps' span against ``Recording duration`` (ms) tells μs from ms."""
    src = tmp_path / "old.tsv"
    want = write_tobii(src)
    text = src.read_text(encoding="utf-8")
    header, rest = text.split("\n", 1)
    src.write_text(re.sub(r" \[[^\]]*\]", "", header) + "\n" + rest, encoding="utf-8")
    root = tmp_path / "data"
    _import(src, "tobii-tsv", root, capsys, *SCREEN)
    gaze = _gaze(load_dataset(root), "eye1")
    np.testing.assert_array_equal(gaze["timestamp"].to_numpy(), want["times"])
    np.testing.assert_array_equal(gaze["x_coordinate"].to_numpy(), want["left"][0])
    assert _sidecar(root)["timestamp"]["Units"] == "us"
    assert _sidecar(root)["SamplingFrequency"] == 600.0


# ------------------------------------------------------------------------------- Pupil Labs
def write_pupil_core(folder: Path, n: int = 90):
    rng = np.random.default_rng(5)
    folder.mkdir()
    header = ("gaze_timestamp,world_index,confidence,norm_pos_x,norm_pos_y,base_data,"
              "gaze_point_3d_x,gaze_point_3d_y,gaze_point_3d_z")
    times = 6813.514389 + np.arange(n) / 200.0 + rng.uniform(0, 1e-4, n)
    x, y, c = rng.uniform(0, 1, n), rng.uniform(0, 1, n), rng.uniform(0.3, 1, n)
    lines = [header] + [f"{t!r},{i // 7},{ci!r},{xi!r},{yi!r},{t - 0.003!r}-0 {t - 0.002!r}-1,"
                        f"1.0,2.0,300.0" for i, (t, ci, xi, yi) in
                        enumerate(zip(times.tolist(), c.tolist(), x.tolist(), y.tolist(),
                                      strict=True))]
    (folder / "gaze_positions.csv").write_text("\n".join(lines) + "\n")
    fix = [(float(times[3]), 120.5, 0.41, 0.52), (float(times[40]), 210.25, 0.6, 0.33)]
    (folder / "fixations.csv").write_text(
        "id,start_timestamp,duration,start_frame_index,end_frame_index,norm_pos_x,norm_pos_y,"
        "dispersion,confidence,method,gaze_point_3d_x,gaze_point_3d_y,gaze_point_3d_z,"
        "base_data\n" + "".join(f"{i},{t!r},{d!r},1,5,{fx!r},{fy!r},1.2,0.9,3d gaze,1,2,3,"
                                f"{t!r}\n" for i, (t, d, fx, fy) in enumerate(fix)))
    blink = (float(times[70]), 0.125)
    (folder / "blinks.csv").write_text(
        "id,start_timestamp,duration,end_timestamp,start_frame_index,index,end_frame_index,"
        "confidence,filter_response,base_data\n"
        f"1,{blink[0]!r},{blink[1]!r},{blink[0] + blink[1]!r},9,10,11,0.8,0.1 0.2,x\n")
    (folder / "info.player.json").write_text(json.dumps({
        "recording_software_name": "Pupil Capture", "recording_software_version": "3.5.1",
        "start_time_synced_s": 6813.5}))
    return {"times": times, "x": x, "y": y, "confidence": c, "fixations": fix, "blink": blink}


def test_pupil_core_export_round_trips(tmp_path, capsys):
    src = tmp_path / "000" / "exports" / "000"
    src.parent.mkdir(parents=True)
    want = write_pupil_core(src)
    root = tmp_path / "data"
    out = _import(src, "pupil-csv", root, capsys)
    assert "eye1 (cyclopean): 90 samples, 0 n/a" in out
    dataset = load_dataset(root)
    gaze = _gaze(dataset, "eye1")
    np.testing.assert_array_equal(gaze["timestamp"].to_numpy(), want["times"])
    np.testing.assert_array_equal(gaze["x_coordinate"].to_numpy(), want["x"])
    np.testing.assert_array_equal(gaze["y_coordinate"].to_numpy(), want["y"])
    np.testing.assert_array_equal(gaze["confidence"].to_numpy(), want["confidence"])
    sidecar = _sidecar(root)
    assert sidecar["SampleCoordinateSystem"] == "gaze-in-world"
    assert sidecar["ManufacturersModelName"] == "Pupil Core"
    assert sidecar["SoftwareVersions"] == "Pupil Capture 3.5.1"
    assert sidecar["SamplingFrequency"] == 200.0
    rows = _physioevents(root)
    assert [(float(r[0]), float(r[1]), float(r[4]), float(r[5])) for r in rows
            if r[2] == "fixation"] == [(t, d / 1000.0, fx, fy)
                                       for t, d, fx, fy in want["fixations"]]
    assert [(float(r[0]), float(r[1])) for r in rows if r[2] == "blink"] == [want["blink"]]
    assert dataset.fixations["x"].tolist() == [f[2] for f in want["fixations"]]


def write_neon(folder: Path, n: int = 100):
    rng = np.random.default_rng(7)
    folder.mkdir()
    t0 = 1_714_650_000_123_456_789
    times = [t0 + k * 5_000_000 + int(rng.integers(0, 1000)) for k in range(n)]
    x = np.round(rng.uniform(0, 1600, n), 3)
    y = np.round(rng.uniform(0, 1200, n), 3)
    worn = np.ones(n)
    worn[60:64] = 0
    ids = "section id,recording id"
    sec = "0f1e2d3c-aaaa-bbbb-cccc-000000000001,5a6b7c8d-aaaa-bbbb-cccc-000000000002"
    (folder / "gaze.csv").write_text(
        f"{ids},timestamp [ns],gaze x [px],gaze y [px],worn,fixation id,blink id,"
        "azimuth [deg],elevation [deg]\n" + "".join(
            f"{sec},{t},{xi!r},{yi!r},{w!r},,,1.5,-2.5\n"
            for t, xi, yi, w in zip(times, x.tolist(), y.tolist(), worn.tolist(), strict=True)))
    fixations = [(times[2], times[30], 801.25, 600.5), (times[40], times[55], 300.0, 250.75)]
    (folder / "fixations.csv").write_text(
        f"{ids},fixation id,start timestamp [ns],end timestamp [ns],duration [ms],"
        "fixation x [px],fixation y [px],azimuth [deg],elevation [deg]\n" + "".join(
            f"{sec},{i + 1},{s},{e},{(e - s) / 1e6},{fx!r},{fy!r},1.0,2.0\n"
            for i, (s, e, fx, fy) in enumerate(fixations)))
    blinks = [(times[60], times[64])]
    (folder / "blinks.csv").write_text(
        f"{ids},blink id,start timestamp [ns],end timestamp [ns],duration [ms]\n"
        + "".join(f"{sec},1,{s},{e},{(e - s) / 1e6}\n" for s, e in blinks))
    events = [(times[0] - 10, "recording.begin"), (times[20], "scene office"),
              (times[-1] + 10, "recording.end")]
    recording = sec.split(",")[1]
    (folder / "events.csv").write_text(
        "recording id,timestamp [ns],name,type\n"
        + "".join(f"{recording},{t},{name},recording\n" for t, name in events))
    (folder / "info.json").write_text(json.dumps({"app_version": "2.8.25-prod",
                                                  "module_serial_number": "841684"}))
    return {"times": times, "x": x, "y": y, "worn": worn, "fixations": fixations,
            "blinks": blinks, "events": events}


def test_pupil_neon_export_round_trips_nanosecond_timestamps(tmp_path, capsys):
    src = tmp_path / "2024-05-02_10-01-02-neon"
    want = write_neon(src)
    root = tmp_path / "data"
    _import(src, "pupil-csv", root, capsys)
    physio = next(root.glob("sub-01/ses-1/beh/*_recording-eye1_physio.tsv.gz"))
    stamps = [int(line.split("\t")[0]) for line in
              gzip.decompress(physio.read_bytes()).decode().splitlines()]
    assert stamps == want["times"]  # the integer nanoseconds, exactly
    dataset = load_dataset(root)
    gaze = _gaze(dataset, "eye1")
    np.testing.assert_array_equal(gaze["x_coordinate"].to_numpy(), want["x"])
    np.testing.assert_array_equal(gaze["y_coordinate"].to_numpy(), want["y"])
    np.testing.assert_array_equal(gaze["worn"].to_numpy(), want["worn"])
    sidecar = _sidecar(root)
    assert (sidecar["ManufacturersModelName"], sidecar["DeviceSerialNumber"]) == ("Neon",
                                                                                  "841684")
    assert sidecar["SamplingFrequency"] == 200.0 and sidecar["timestamp"]["Units"] == "ns"
    rows = _physioevents(root)
    assert [(int(r[0]), int(r[1]), float(r[4]), float(r[5])) for r in rows
            if r[2] == "fixation"] == [(s, e - s, fx, fy) for s, e, fx, fy in want["fixations"]]
    assert [(int(r[0]), int(r[1])) for r in rows if r[2] == "blink"] == [
        (s, e - s) for s, e in want["blinks"]]
    assert [(int(r[0]), r[3]) for r in rows if r[2] == "message"] == want["events"]
    assert len(dataset.fixations) == 2


def test_bad_pupil_and_tobii_input_names_file_and_line(tmp_path, capsys):
    src = tmp_path / "neon"
    write_neon(src)
    lines = (src / "gaze.csv").read_text().splitlines()
    lines[7] = lines[7].rsplit(",", 5)[0]  # a row cut short
    (src / "gaze.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError) as caught:
        read_tracker_log(src, "pupil-csv")
    assert (caught.value.path, caught.value.line) == (str(src / "gaze.csv"), 8)
    tobii = tmp_path / "t.tsv"
    write_tobii(tobii)
    lines = tobii.read_text().splitlines()
    fields = lines[9].split("\t")  # line 10: an eye-tracker sample with a valid left eye
    assert fields[TOBII_HEADER.index("Sensor")] == "Eye Tracker"
    fields[TOBII_HEADER.index("Gaze point left X [DACS px]")] = "12,5x"
    lines[9] = "\t".join(fields)
    tobii.write_text("\n".join(lines) + "\n")
    status, _, err = _cli(["import", "eyetracking", str(tobii), "--format", "tobii-tsv",
                           "--data", str(tmp_path / "d"), "--participant", "01", "--task",
                           "freeview", "--run", "1", *SCREEN], capsys)
    assert status == 2 and err.count("\n") == 1 and f"{tobii}:10: " in err


# ------------------------------------------------------------------------------ EyeLink EDF
def _edf_files():
    eyelinkio = pytest.importorskip("eyelinkio")
    folder = Path(eyelinkio.__file__).parent / "tests" / "data"
    files = sorted(folder.glob("*.edf"))
    assert len(files) == 3, files
    return files


@pytest.mark.parametrize("name", ["test_raw.edf", "test_2_raw.edf", "test_raw_binocular.edf"])
def test_eyelinkio_shipped_edf_imports_every_sample_and_event(name, tmp_path, capsys):
    import eyelinkio

    src = next(p for p in _edf_files() if p.name == name)
    edf = eyelinkio.read_edf(str(src))
    capsys.readouterr()
    root = tmp_path / "data"
    out = _import(src, "eyelink-edf", root, capsys, *SCREEN)
    info, discrete = edf["info"], edf["discrete"]
    samples, fields = edf["samples"], info["sample_fields"]
    eyes = ["left", "right"] if info["eye"] == "BINOCULAR" else ["left"]
    dataset = load_dataset(root)
    for index, eye in enumerate(eyes, start=1):
        label = f"eye{index}"
        gaze = _gaze(dataset, label)
        assert len(gaze) == samples.shape[1]
        assert f"{label} ({eye}): {samples.shape[1]} samples" in out
        suffix = "" if len(eyes) == 1 else f"_{eye}"
        np.testing.assert_array_equal(gaze["timestamp"].to_numpy(), edf["times"])
        for column, key in (("x_coordinate", "xpos"), ("y_coordinate", "ypos"),
                            ("pupil_size", "ps")):
            np.testing.assert_array_equal(gaze[column].to_numpy(),
                                          samples[fields.index(key + suffix)])
        sidecar = _sidecar(root, label)
        assert sidecar["SamplingFrequency"] == info["sfreq"]
        assert sidecar["RecordedEye"] == eye
        assert sidecar["ScreenResolution"] == [int(v) for v in info["screen_coords"]]
        assert "area" in sidecar["pupil_size"]["Description"]  # the validator asks for it
        rows = _physioevents(root, label)
        code = index - 1
        for kind, label_ in (("fixations", "fixation"), ("saccades", "saccade"),
                             ("blinks", "blink")):
            table = discrete[kind]
            mine = table[table["eye"] == code] if len(eyes) == 2 else table
            got = [(float(r[0]), float(r[1])) for r in rows if r[2] == label_]
            assert got == [(float(s), float(e) - float(s)) for s, e in
                           zip(mine["stime"], mine["etime"], strict=True)]
        assert sum(r[2] == "message" for r in rows) == len(discrete["messages"])
        listed = dataset.fixations[dataset.fixations["recording"] == label]
        assert len(listed) == (np.sum(discrete["fixations"]["eye"] == code) if len(eyes) == 2
                               else len(discrete["fixations"]))


def test_truncated_edf_is_refused_with_one_line(tmp_path, capsys):
    source = next(p for p in _edf_files() if p.name == "test_raw.edf")
    for size in (100, 300_000):
        cut = tmp_path / f"cut{size}.edf"
        cut.write_bytes(source.read_bytes()[:size])
        status, out, err = _cli(["import", "eyetracking", str(cut), "--format",
                                 "eyelink-edf", "--data", str(tmp_path / "d"),
                                 "--participant", "01", "--task", "freeview", "--run", "1",
                                 *SCREEN], capsys)
        assert status == 2 and err.count("\n") == 1 and f"{cut}" in err
        assert "truncated" in err and "Traceback" not in err
    (tmp_path / "x.edf").write_text("** not binary\n")
    with pytest.raises(DataError, match="not an EyeLink EDF file") as caught:
        read_tracker_log(tmp_path / "x.edf", "eyelink-edf")
    assert caught.value.line == 1


# -------------------------------------------------------------------------- BIDS validation
def _validator() -> list[str] | None:
    import sys

    local = Path(sys.executable).parent / "bids-validator-deno"
    if local.exists():
        return [str(local)]
    found = shutil.which("bids-validator-deno")
    return [found] if found else None


def test_imported_dataset_is_bids_valid(tmp_path, capsys):
    command = _validator()
    if command is None:
        pytest.skip("bids-validator-deno is not installed (a dev dependency)")
    root = tmp_path / "data"
    write_asc(tmp_path / "s02.asc", rate=1000, eyes=("left", "right"), n=300)
    _import(tmp_path / "s02.asc", "eyelink-asc", root, capsys, *SCREEN)
    write_tobii(tmp_path / "t.tsv")
    _import(tmp_path / "t.tsv", "tobii-tsv", root, capsys, *SCREEN, run=2)
    write_pupil_core(tmp_path / "core")
    _import(tmp_path / "core", "pupil-csv", root, capsys, run=3)
    write_neon(tmp_path / "neon")
    _import(tmp_path / "neon", "pupil-csv", root, capsys, run=4)
    done = subprocess.run([*command, str(root), "--json"], capture_output=True, text=True,
                          timeout=300)
    try:
        report = json.loads(done.stdout)
    except json.JSONDecodeError:
        pytest.fail(f"bids-validator-deno gave no report (it crashes on some invalid "
                    f"datasets): {done.stderr.strip()[-300:]}")
    errors = [issue for issue in report["issues"]["issues"] if issue["severity"] == "error"]
    assert errors == [], errors


def test_asc_optional_sample_columns_prescaler_and_message_offsets(tmp_path):
    """VEL, RES and INPUT columns in EDF2ASC's order, CR flags, PRESCALER dividing positions,
    a message written with an offset, and an unknown line counted (with its first line)."""
    src = tmp_path / "cols.asc"
    src.write_text(
        "MSG\t990 -12 DISPLAY_COORDS 0 0 1023 767\n"
        "START\t1000 \tLEFT\tSAMPLES\tEVENTS\n"
        "PRESCALER\t10\nVPRESCALER\t10\n"
        "SAMPLES\tGAZE\tLEFT\tVEL\tRES\tRATE\t500.00\tTRACKING\tCR\tFILTER\t2\tINPUT\n"
        "1000\t 5120\t 3840\t 1000.0\t 15\t -25\t 38.5\t 31.0\t 127\tC.R..\n"
        "1002\t   .\t   .\t    0.0\t   .\t   .\t 38.5\t 31.0\t 127\t.....\n"
        "HTARGET 3\n"
        "1004\t 5125\t 3845\t 1001.0\t 20\t -20\t 38.6\t 31.1\t 0\t.....\n"
        "HTARGET 4\n"
        "END\t1004 \tSAMPLES\tEVENTS\tRES\t 38.54\t 31.12\n")
    log = read_tracker_log(src, "eyelink-asc")
    (eye,) = log.recordings
    np.testing.assert_array_equal(eye.timestamp, [1000, 1002, 1004])
    np.testing.assert_array_equal(eye.x, [512.0, NAN, 512.5])
    np.testing.assert_array_equal(eye.y, [384.0, NAN, 384.5])
    np.testing.assert_array_equal(eye.pupil, [1000.0, 0.0, 1001.0])
    np.testing.assert_array_equal(eye.extra["x_velocity"], [1.5, NAN, 2.0])
    np.testing.assert_array_equal(eye.extra["y_velocity"], [-2.5, NAN, -2.0])
    np.testing.assert_array_equal(eye.extra["x_resolution"], [38.5, 38.5, 38.6])
    np.testing.assert_array_equal(eye.extra["input_port"], [127.0, 127.0, 0.0])
    assert log.screen_resolution == (1024, 768)
    assert log.unknown_lines == {"HTARGET": 2} and log.unknown_first_line == {"HTARGET": 8}
    assert log.notes["prescaler"] == 10.0
