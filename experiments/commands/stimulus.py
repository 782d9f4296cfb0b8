"""``impep stimulus``: look at and listen to any trial before running it.

``SOURCE`` is a stimulus preset (``impep stimulus list``: e.g. ``exp1-symmetric-45-right``,
``exp3-plaid-up``, ``alternating-left-to-right``) or a protocol (a shipped name such as
``exp1-aperture-coherence`` or a ``.toml`` path) with ``--trial N`` (1-based, in the order the
session would present them for ``--participant`` / ``--session``, or ``--seed``; protocols
that depend on the pre-run need the subject's orientation, written with ``=`` because it
starts with a minus sign: ``--orientation=-45/+45``).

* ``impep stimulus preview SOURCE --trial N --frame K --out frame.png``: one frame as the
  display would be driven (grey levels through its calibration; ``--stretch`` maps the
  grating's luminance range to 0..255 for viewing);
* ``impep stimulus movie SOURCE --trial N --out trial.mp4`` (or ``.gif``): the whole trial,
  fixation/cue interval included, at the stimulus frame rate;
* ``impep stimulus audio SOURCE --trial N --out sound.wav``: the trial's sound (loudspeaker
  feeds, or ``--binaural`` / ``--hrir FILE.sofa`` for headphones), at ``--level-db-spl`` when
  ``--calibration-db-spl`` gives the rig's level for a full-scale sine;
* ``impep stimulus list``: the presets and the shipped protocols.

Every output records what made it (source, trial, parameters, seed): PNG text chunks, and a
``<file>.json`` beside WAV, GIF and MP4 files. ``--out`` is checked before anything is
rendered: a wrong file ending, a folder, or a path under a file is a one-line error.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from impep.experiments.commands._types import seed
from impep.models.errors import ConfigError, ImpepError

__all__ = ["register", "resolve_source", "ResolvedStimulus"]


@dataclass(frozen=True)
class ResolvedStimulus:
    """What a SOURCE and trial resolve to: the lazy movie and/or the sound's parameters.

    Attributes
    ----------
    label : str
        Human description (preset name, or protocol and trial).
    frames : stimuli.gratings.GratingFrames or None
    audio : stimuli.audio.PannedNoiseParams or None
    audio_seed : int
        Seed of the sound's noise.
    fixation_s : float
        Fixation/cue interval before the stimulus, s (0 for presets).
    metadata : dict
        JSON-ready provenance.
    """

    label: str
    frames: Any
    audio: Any
    audio_seed: int
    fixation_s: float
    metadata: dict


def resolve_source(source: str, *, trial: int | None = None, display: str | None = None,
                   participant: str = "01", session: str = "1", seed: int | None = None,
                   orientation: str | None = None) -> ResolvedStimulus:
    """Resolve a preset name or a protocol (+ trial) to its stimulus.

    Raises
    ------
    ConfigError, ProtocolError
        Unknown source, a trial number out of range, or a missing ``orientation`` for a
        protocol that depends on the pre-run.
    """
    from impep.stimuli import audio, gratings

    if source in gratings.visual_preset_names() or source in audio.audio_preset_names():
        if trial not in (None, 1):
            raise ConfigError(f"--trial {trial}: a preset is a single trial (use 1 or omit it)")
        if source in gratings.visual_preset_names():
            params = gratings.visual_preset(source)
            generator = (gratings.plaid if isinstance(params, gratings.PlaidParams)
                         else gratings.aperture_array)
            frames = generator(display or "thesis-crt", params)
            meta = {"source": source, "kind": "visual preset", "display": frames.display.name,
                    "generator": generator.__name__, "params": dataclasses.asdict(params)}
            return ResolvedStimulus(source, frames, None, 0, 0.0, meta)
        params = audio.audio_preset(source)
        audio_seed = 0 if seed is None else int(seed)
        meta = {"source": source, "kind": "audio preset", "seed": audio_seed,
                "params": dataclasses.asdict(params)}
        return ResolvedStimulus(source, None, params, audio_seed, 0.0, meta)
    # 0 is an out-of-range trial number, not "the default": only None means trial 1
    return _resolve_protocol(source, 1 if trial is None else trial, display, participant,
                             session, seed, orientation)


def _resolve_protocol(source, number, display, participant, session, seed, orientation):
    from impep.experiments.protocol import load_protocol
    from impep.experiments.trials import build_stimulus, derive_seed, make_trial_list
    from impep.models.errors import ProtocolError
    from impep.stimuli import gratings
    from impep.stimuli.display import Display, frame_schedule

    try:
        protocol = load_protocol(source)
    except ProtocolError as exc:
        if "no such protocol" not in str(exc):
            raise
        raise ConfigError(f"{source!r} is neither a stimulus preset (impep stimulus list) nor "
                          f"a protocol: {exc}") from None
    session_seed = (derive_seed(protocol.seed, protocol.task, participant, session)
                    if seed is None else int(seed))
    dependency = None
    if protocol.depends_on is not None:
        if orientation is None:
            # with '=': argparse takes a separate value starting with '-' for an option
            raise ConfigError(f"{protocol.name} takes each subject's orientation from "
                              f"{protocol.depends_on.protocol}: pass --orientation=A/B "
                              "(e.g. --orientation=-45/+45)")
        dependency = {protocol.depends_on.factor: orientation}
    trials = make_trial_list(protocol, session_seed, dependency=dependency)
    if not 1 <= number <= len(trials):
        raise ConfigError(f"--trial must be within [1, {len(trials)}] for {protocol.name}, "
                          f"got {number}")
    trial = trials[number - 1]
    stimulus = build_stimulus(protocol, trial)
    frames = None
    if stimulus.has_visual:
        if display is None:
            frames = stimulus.visual_frames()
        else:
            chosen = Display.preset(display)
            params = stimulus.visual_params
            cls = (gratings.PlaidParams if stimulus.visual_generator == "plaid"
                   else gratings.ApertureArrayParams)
            frame_schedule(chosen, cls(**params).fps, exact=stimulus.exact_timing)
            frames = getattr(gratings, stimulus.visual_generator)(chosen, cls(**params))
    audio_params = stimulus.noise_params() if stimulus.has_audio else None
    label = f"{protocol.name} trial {number} ({trial.condition or 'fixed'})"
    meta = {"source": source, "kind": "protocol", "protocol": protocol.name,
            "participant": participant, "session": session, "session_seed": session_seed,
            "trial": trial.to_dict(), "visual_generator": stimulus.visual_generator,
            "visual_params": _jsonable(stimulus.visual_params),
            "audio_params": _jsonable(stimulus.audio_params),
            "display": frames.display.name if frames is not None else protocol.stimulus.display}
    return ResolvedStimulus(label, frames, audio_params, trial.seed, stimulus.fixation_s, meta)


def _jsonable(value):
    return json.loads(json.dumps(value, default=str)) if value is not None else None


# --- actions ---------------------------------------------------------------------------------


def _resolve_from_args(args: argparse.Namespace) -> ResolvedStimulus:
    return resolve_source(args.source, trial=args.trial, display=args.display,
                          participant=args.participant, session=args.session, seed=args.seed,
                          orientation=args.orientation)


def _need_frames(resolved: ResolvedStimulus):
    if resolved.frames is None:
        raise ConfigError(f"{resolved.label} has no visual stimulus (try impep stimulus audio)")
    return resolved.frames


def _check_out(path: Path, suffixes: tuple[str, ...]) -> Path:
    """Refuse a bad ``--out`` before anything is rendered (imported here: reports.build
    pulls in pandas, which every ``impep`` start-up would otherwise pay for)."""
    from impep.models.files import check_output_file

    return check_output_file(path, suffixes=suffixes)


def _to_image(frames, frame: np.ndarray | None, *, stretch: bool, k: int | None = None,
              fixation: bool = False) -> np.ndarray:
    """uint8 image of frame ``k`` (or the cue screen): driven grey levels, or stretched."""
    if not stretch:
        return frames.fixation_frame("grey") if fixation else frames.frame(k, "grey")
    lum = frames.fixation_frame() if fixation else frames.frame(k)
    low, high = frames.params.low_cd_m2, frames.params.high_cd_m2
    margin = 0.15 * (high - low)
    scaled = (lum - (low - margin)) / (high - low + 2 * margin)
    return np.round(np.clip(scaled, 0.0, 1.0) * 255).astype(np.uint8)


def _schedule_line(frames) -> str:
    from impep.stimuli.display import frame_schedule

    return frame_schedule(frames.display, frames.fps).describe()


def _preview(args: argparse.Namespace) -> int:
    from PIL import Image
    from PIL.PngImagePlugin import PngInfo

    out = _check_out(args.out, (".png",))
    resolved = _resolve_from_args(args)
    frames = _need_frames(resolved)
    if args.time is not None:
        k = frames.index_at(args.time)
    else:
        k = args.frame
    if args.fixation:
        image = _to_image(frames, None, stretch=args.stretch, fixation=True)
        what = "fixation/cue screen"
    else:
        frames.time_of(k)  # validates the index
        image = _to_image(frames, None, stretch=args.stretch, k=k)
        what = f"frame {k} (t = {frames.time_of(k):.4f} s)"
    info = PngInfo()
    meta = {**resolved.metadata, "frame": None if args.fixation else k, "stretch": args.stretch}
    info.add_text("impep", json.dumps(meta, default=str))
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image).save(out, pnginfo=info)
    print(f"{resolved.label}: {what} -> {out}")
    print(f"  {frames.display.name or 'display'} {frames.display.width_px}x"
          f"{frames.display.height_px}; {_schedule_line(frames)}")
    if frames.loop_discontinuity_deg:
        jumps = ", ".join(f"{j:+.3f}" for j in frames.loop_discontinuity_deg)
        print(f"  {frames.cycle_frames}-frame cycle; loop jump per grating: {jumps} deg")
    if args.stretch:
        print("  contrast stretched for viewing (not the driven grey levels)")
    return 0


def _movie(args: argparse.Namespace) -> int:
    out = _check_out(args.out, (".gif", ".mp4"))
    _check_out(Path(f"{out}.json"), ())
    resolved = _resolve_from_args(args)
    frames = _need_frames(resolved)
    fixation_s = resolved.fixation_s if args.fixation_s is None else args.fixation_s
    if fixation_s < 0:
        raise ConfigError(f"--fixation-s must be >= 0, got {fixation_s}")
    n_fixation = int(round(fixation_s * frames.fps))
    first = frames.index_at(args.start_s)
    if args.duration_s is None:
        last = frames.n_frames
    else:
        if args.duration_s <= 0:
            raise ConfigError(f"--duration-s must be > 0, got {args.duration_s}")
        last = min(frames.n_frames, first + max(1, math.ceil(args.duration_s * frames.fps)))
    if not 0 < args.scale <= 4:
        raise ConfigError(f"--scale must be within ]0, 4], got {args.scale}")
    suffix = out.suffix.lower()
    out.parent.mkdir(parents=True, exist_ok=True)

    def images():
        cue = _to_image(frames, None, stretch=args.stretch, fixation=True) if n_fixation else None
        for _ in range(n_fixation):
            yield _resize(cue, args.scale)
        for k in range(first, last):
            yield _resize(_to_image(frames, None, stretch=args.stretch, k=k), args.scale)

    count = n_fixation + last - first
    if suffix == ".mp4":
        _write_mp4(out, images(), frames.fps)
        timing = f"{frames.fps:g} frames/s (exact in the container)"
    else:
        delays = _write_gif(out, images(), frames.fps, count)
        timing = (f"GIF delays of {sorted(set(delays))} ms (10 ms steps) averaging "
                  f"{np.mean(delays):.2f} ms")
    meta = {**resolved.metadata, "first_frame": first, "last_frame": last - 1,
            "fixation_frames": n_fixation, "fps": frames.fps, "scale": args.scale,
            "stretch": args.stretch}
    Path(str(out) + ".json").write_text(json.dumps(meta, indent=2, default=str) + "\n")
    print(f"{resolved.label}: {count} frames ({n_fixation} fixation + stimulus frames "
          f"{first}..{last - 1}) -> {out}")
    print(f"  {timing}; {_schedule_line(frames)}")
    return 0


def _resize(image: np.ndarray, scale: float) -> np.ndarray:
    if scale == 1:
        return image
    import cv2

    height, width = image.shape
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def _write_mp4(path: Path, images, fps: float) -> None:
    import cv2

    writer = None
    try:
        for image in images:
            if writer is None:
                height, width = image.shape
                writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps,
                                         (width, height), isColor=False)
                if not writer.isOpened():
                    raise ConfigError(f"OpenCV cannot write MP4 to {path} (no mp4v encoder); "
                                      "write a .gif instead")
            writer.write(image)
    finally:
        if writer is not None:
            writer.release()


def _write_gif(path: Path, images, fps: float, count: int) -> list[int]:
    from PIL import Image

    # GIF delays are whole centiseconds: spread the rounding so the total time stays exact
    ends = np.round(np.arange(1, count + 1) * 100 / fps).astype(int)
    delays = list(np.diff(np.concatenate([[0], ends])) * 10)
    pictures = [Image.fromarray(image) for image in images]
    pictures[0].save(path, save_all=True, append_images=pictures[1:], duration=delays,
                     loop=0, optimize=False)
    return [int(d) for d in delays]


def _audio(args: argparse.Namespace) -> int:
    from impep.stimuli.audio import level_db_spl, panned_noise, write_wav
    from impep.stimuli.spatial import HRIRSet

    out = _check_out(args.out, (".wav",))
    _check_out(Path(f"{out}.json"), ())
    resolved = _resolve_from_args(args)
    if resolved.audio is None:
        raise ConfigError(f"{resolved.label} has no sound (try impep stimulus preview)")
    changes: dict[str, Any] = {}
    if args.calibration_db_spl is not None:
        changes["calibration_db_spl"] = args.calibration_db_spl
    if args.level_db_spl is not None:
        changes["level_db_spl"] = args.level_db_spl
    if args.duration_s is not None:
        changes["duration_s"] = args.duration_s
    if args.sample_rate_hz is not None:
        changes["sample_rate_hz"] = args.sample_rate_hz
    params = resolved.audio.replace(**changes) if changes else resolved.audio
    hrirs = HRIRSet.from_sofa(args.hrir) if args.hrir else None
    if hrirs is not None and args.sample_rate_hz is None:
        params = params.replace(sample_rate_hz=int(round(hrirs.fs)))
    trial = panned_noise(params, resolved.audio_seed, binaural=args.binaural, hrirs=hrirs)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {**resolved.metadata, "audio": trial.metadata(),
            "hrir": str(args.hrir) if args.hrir else None}
    write_wav(out, trial.signal, trial.fs, sample_format=args.format, metadata=meta)
    print(f"{resolved.label}: {trial.signal.shape[0] / trial.fs:g} s, {trial.fs} Hz, "
          f"{trial.rendering}, seed {trial.seed} -> {out}")
    tr = params.trajectory()
    low, high = tr.extent_deg
    print(f"  {tr.motion} at {tr.speed_deg_s:g} deg/s between {low:+g} and {high:+g} deg "
          f"(loudspeakers at +-{math.degrees(params.theta0):.2f} deg, {params.normalisation} "
          "normalisation)")
    if trial.level_db_spl is None:
        print("  level not set: pass --calibration-db-spl (the rig's dB SPL for a full-scale "
              "sine) to play it at --level-db-spl")
    else:
        channels = "loudest" if trial.rendering != "loudspeakers" else "sum"
        print(f"  {level_db_spl(trial.signal, params.calibration_db_spl, channels=channels):.1f}"
              f" dB SPL with calibration {params.calibration_db_spl:g} dB SPL at full scale")
    return 0


def _list(args: argparse.Namespace) -> int:
    from impep.experiments.protocol import load_protocol, shipped_protocols
    from impep.stimuli.audio import audio_preset_names
    from impep.stimuli.display import DISPLAY_PRESETS
    from impep.stimuli.gratings import visual_preset_names

    print("displays:")
    for name, d in DISPLAY_PRESETS.items():
        print(f"  {name}: {d.width_px}x{d.height_px}, {d.width_cm:g} x {d.height_cm:g} cm at "
              f"{d.distance_cm:g} cm, {d.refresh_hz:g} Hz")
    print("visual presets:")
    for name in visual_preset_names():
        print(f"  {name}")
    print("audio presets:")
    for name in audio_preset_names():
        print(f"  {name}")
    print("protocols (use --trial N):")
    for name in shipped_protocols(kind="psychophysics"):
        try:
            print(f"  {name}: {load_protocol(name).n_trials} trials")
        except ImpepError as exc:  # a broken shipped file should not hide the others
            print(f"  {name}: invalid ({exc})")
    return 0


def _add_source(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", metavar="SOURCE",
                        help="a stimulus preset (impep stimulus list) or a protocol name/path")
    parser.add_argument("--trial", type=int, metavar="N",
                        help="trial number of a protocol, 1-based (default 1)")
    parser.add_argument("--participant", default="01", metavar="LABEL",
                        help="participant label that sets the trial order (default 01)")
    parser.add_argument("--session", default="1", metavar="LABEL",
                        help="session label that sets the trial order (default 1)")
    parser.add_argument("--seed", type=seed, metavar="N",
                        help="session seed (protocols) or noise seed (audio presets)")
    parser.add_argument("--orientation", metavar="A/B",
                        help="the pre-run orientation for protocols that depend on it; write "
                             "it with '=' when it starts with '-': --orientation=-45/+45")
    parser.add_argument("--display", metavar="PRESET",
                        help="display preset (default: the protocol's, or thesis-crt)")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``impep stimulus`` with ``preview``, ``movie``, ``audio`` and ``list``."""
    parser = subparsers.add_parser("stimulus", help="preview a trial's frames and sound",
                                   description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    actions = parser.add_subparsers(dest="stimulus_action", metavar="ACTION")

    def usage(_args):
        parser.print_help()
        return 2

    parser.set_defaults(func=usage)

    preview = actions.add_parser("preview", help="one frame as a PNG")
    _add_source(preview)
    when = preview.add_mutually_exclusive_group()
    when.add_argument("--frame", type=int, default=0, metavar="K",
                      help="stimulus frame index, 0-based (default 0)")
    when.add_argument("--time", type=float, metavar="T", help="time from stimulus onset, s")
    when.add_argument("--fixation", action="store_true", help="the fixation/cue screen")
    preview.add_argument("--stretch", action="store_true",
                         help="stretch the grating's luminance range to 0..255 for viewing")
    preview.add_argument("--out", required=True, type=Path, metavar="FILE.png")
    preview.set_defaults(func=_preview)

    movie = actions.add_parser("movie", help="an animated preview (MP4 or GIF) of a trial")
    _add_source(movie)
    movie.add_argument("--out", required=True, type=Path, metavar="FILE.mp4|FILE.gif")
    movie.add_argument("--start-s", type=float, default=0.0, metavar="T",
                       help="first stimulus time, s (default 0)")
    movie.add_argument("--duration-s", type=float, metavar="T",
                       help="stimulus time to include, s (default: all of it)")
    movie.add_argument("--fixation-s", type=float, metavar="T",
                       help="cue screen before the stimulus, s (default: the protocol's)")
    movie.add_argument("--scale", type=float, default=1.0, metavar="X",
                       help="resize factor (default 1)")
    movie.add_argument("--stretch", action="store_true",
                       help="stretch the grating's luminance range to 0..255 for viewing")
    movie.set_defaults(func=_movie)

    audio = actions.add_parser("audio", help="the trial's sound as a WAV file")
    _add_source(audio)
    audio.add_argument("--out", required=True, type=Path, metavar="FILE.wav")
    audio.add_argument("--calibration-db-spl", type=float, metavar="DB",
                       help="the rig's dB SPL at the listener for a full-scale sine")
    audio.add_argument("--level-db-spl", type=float, metavar="DB",
                       help="level to play at (default: the protocol's, 60)")
    audio.add_argument("--binaural", action="store_true",
                       help="headphone rendering of the two loudspeakers (spherical head)")
    audio.add_argument("--hrir", type=Path, metavar="FILE.sofa",
                       help="headphone rendering through a SOFA HRIR set")
    audio.add_argument("--duration-s", type=float, metavar="T",
                       help="render only the first T seconds")
    audio.add_argument("--sample-rate-hz", type=int, metavar="HZ", help="sampling rate")
    audio.add_argument("--format", choices=("int16", "int32", "float32"), default="int16",
                       help="WAV sample format (default int16)")
    audio.set_defaults(func=_audio)

    listing = actions.add_parser("list", help="list presets and protocols")
    listing.set_defaults(func=_list)
