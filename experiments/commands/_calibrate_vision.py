"""``impep calibrate stereo`` and ``impep calibrate camera-imu`` (thesis sec. 4.2.3).

Registered by :mod:`impep.experiments.commands.calibrate` beside ``binaural``.

``stereo``
    Chessboard image pairs -> intrinsics, distortion, R, T, rectification and its maps, the
    rectified :class:`impep.models.camera.StereoCameraModel`, the reprojection errors per view, and
    sigma_min for the vision sensor model (:mod:`impep.hardware.calibration`). Pairs come from a
    folder (``left*`` / ``right*`` files matched by the rest of their names), two globs, or
    side-by-side images.
``camera-imu``
    Images of a vertical chessboard from one camera (the right one by default, the thesis's
    dominant eye) and the IMU's specific force at each image (a CSV file ``image,ax,ay,az``
    in m/s^2, several rows per image allowed and averaged) -> the rotation of eqs 4.7-4.8 and
    the per-frame residual angles of Fig. 4.10.
"""

from __future__ import annotations

import argparse
import csv
import glob
import json
import re
import sys
from pathlib import Path

import numpy as np

from impep.models.errors import ConfigError, DataError
from impep.models.files import check_writable

__all__ = ["add_camera_imu", "add_stereo"]

_IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"}


def _read_image(path: Path) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise DataError("cannot read this image (missing, or not an image OpenCV reads)",
                        path=str(path))
    return image


def _glob(pattern: str, what: str) -> list[Path]:
    paths = sorted(Path(p) for p in glob.glob(pattern))
    paths = [p for p in paths if p.suffix.lower() in _IMAGE_SUFFIXES]
    if not paths:
        raise ConfigError(f"{what} {pattern!r} matches no image files")
    return paths


def _pairs_in_folder(folder: Path) -> list[tuple[str, Path, Path]]:
    if not folder.is_dir():
        raise ConfigError(f"--pairs {folder} is not a folder")
    sides: dict[str, dict[str, Path]] = {"left": {}, "right": {}}
    for path in sorted(folder.iterdir()):
        match = re.match(r"(left|right)(.*)$", path.name, flags=re.IGNORECASE)
        if match and path.suffix.lower() in _IMAGE_SUFFIXES:
            sides[match.group(1).lower()][match.group(2)] = path
    keys = sorted(set(sides["left"]) & set(sides["right"]))
    unmatched = sorted(set(sides["left"]) ^ set(sides["right"]))
    if unmatched:
        print(f"note: {len(unmatched)} image(s) without a partner ignored: "
              f"{', '.join(unmatched[:5])}", file=sys.stderr)
    if not keys:
        raise ConfigError(f"no left*/right* image pairs in {folder} (name them left_01.png, "
                          "right_01.png, ...)")
    return [(f"pair{key}", sides["left"][key], sides["right"][key]) for key in keys]


def _load_pairs(args: argparse.Namespace):
    from impep.hardware.calibration import split_side_by_side

    if args.pairs is not None:
        triples = _pairs_in_folder(args.pairs)
        names = [name for name, _, _ in triples]
        return names, [_read_image(p) for _, p, _ in triples], [_read_image(p)
                                                                 for _, _, p in triples]
    if args.side_by_side is not None:
        paths = _glob(args.side_by_side, "--side-by-side")
        halves = [split_side_by_side(_read_image(p)) for p in paths]
        return [p.name for p in paths], [h[0] for h in halves], [h[1] for h in halves]
    if args.left is None or args.right is None:
        raise ConfigError("give --pairs DIR, or --left GLOB and --right GLOB, or "
                          "--side-by-side GLOB")
    left, right = _glob(args.left, "--left"), _glob(args.right, "--right")
    if len(left) != len(right):
        raise ConfigError(f"--left matches {len(left)} images but --right {len(right)}")
    return ([f"{a.name}+{b.name}" for a, b in zip(left, right, strict=True)],
            [_read_image(p) for p in left], [_read_image(p) for p in right])


def _progress():
    from rich.progress import Progress

    return Progress(transient=True, disable=not sys.stderr.isatty())


def _stereo(args: argparse.Namespace) -> int:
    from impep.hardware.calibration import ChessboardSpec, calibrate_stereo

    check_writable(args.out, overwrite=args.force)  # before the images are read
    if not args.no_maps:
        check_writable(args.out.with_suffix(".maps.npz"), overwrite=args.force)
    spec = ChessboardSpec.parse(args.pattern, args.square_mm)
    names, left, right = _load_pairs(args)
    with _progress() as progress:
        task = progress.add_task("finding chessboards", total=len(names))
        cal = calibrate_stereo(left, right, spec, image_names=names,
                               progress=lambda done, total: progress.update(task,
                                                                            completed=done))
    out = cal.save(args.out, maps=not args.no_maps, overwrite=args.force)
    if args.plot is not None:
        _plot_stereo(cal, args.plot)
    if args.json:
        print(json.dumps({k: v for k, v in cal.to_dict().items() if k != "frame_errors_px"},
                         indent=2))
        return 0
    model = cal.camera_model()
    width, height = cal.image_size
    print(f"stereo calibration written to {out}"
          + ("" if args.no_maps else f" (rectification maps: {out.with_suffix('.maps.npz')})"))
    print(f"  {len(cal.image_names)} of {len(names)} pairs used ({width}x{height}, "
          f"{spec.columns}x{spec.rows} corners, {1000 * spec.square_m:g} mm squares)"
          + (f"; rejected (board not found in both): {', '.join(cal.rejected)}"
             if cal.rejected else ""))
    for side, k, d in (("left", cal.camera_matrix_left, cal.dist_left),
                       ("right", cal.camera_matrix_right, cal.dist_right)):
        print(f"  {side:<5}  f = ({k[0, 0]:.2f}, {k[1, 1]:.2f}) px, principal point = "
              f"({k[0, 2]:.2f}, {k[1, 2]:.2f}) px, distortion = "
              f"[{', '.join(f'{v:.4g}' for v in d)}]")
    print(f"  baseline |T| = {1000 * float(np.linalg.norm(cal.translation)):.2f} mm; rectified "
          f"model: f = {model.focal_px:.2f} px, b = {1000 * model.baseline_m:.2f} mm, "
          f"c = ({model.cx:.2f}, {model.cy:.2f}) px")
    print(f"  RMS reprojection error: left {cal.rms_left:.3f} px, right {cal.rms_right:.3f} px, "
          f"stereo {cal.rms_stereo:.3f} px")
    worst = np.argsort(cal.frame_errors.max(axis=1))[::-1][:5]
    print("  worst views: " + ", ".join(
        f"{cal.image_names[i]} {cal.frame_errors[i].max():.3f} px" for i in worst))
    print(f"  sigma_min = {cal.sigma_min_px:.3f} px (largest view error; disparity "
          f"{cal.sigma_disparity_px:.3f} px) = {1000 * cal.sigma_min_m:.2f} mm of depth at "
          f"{cal.nearest_distance_m:.2f} m, the nearest target distance")
    return 0


def _plot_stereo(cal, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(6.0, 0.35 * len(cal.image_names)), 3.5))
    x = np.arange(len(cal.image_names))
    ax.bar(x - 0.2, cal.frame_errors[:, 0], 0.4, label="left camera")
    ax.bar(x + 0.2, cal.frame_errors[:, 1], 0.4, label="right camera")
    ax.axhline(cal.sigma_min_px, color="k", lw=1, ls="--",
               label=f"sigma_min = {cal.sigma_min_px:.3f} px")
    ax.set_xticks(x, cal.image_names, rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("RMS reprojection error (px)")
    ax.set_title("Stereo calibration: reprojection error per view")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _read_imu_csv(path: Path) -> dict[str, np.ndarray]:
    try:
        handle = path.open(newline="")
    except OSError:
        raise DataError("cannot open the IMU file", path=str(path)) from None
    rows: dict[str, list[list[float]]] = {}
    with handle:
        reader = csv.DictReader(handle)
        missing = {"image", "ax", "ay", "az"} - set(reader.fieldnames or ())
        if missing:
            raise DataError(f"the IMU file needs the columns image,ax,ay,az (m/s^2); missing "
                            f"{sorted(missing)}", path=str(path), line=1)
        for row in reader:
            try:
                values = [float(row[c]) for c in ("ax", "ay", "az")]
            except (TypeError, ValueError):
                raise DataError(f"ax, ay, az must be numbers, got {row}", path=str(path),
                                line=reader.line_num) from None
            rows.setdefault(Path(row["image"]).name, []).append(values)
    if not rows:
        raise DataError("the IMU file has no rows", path=str(path))
    return {name: np.asarray(v) for name, v in rows.items()}


def _camera_imu(args: argparse.Namespace) -> int:
    from impep.hardware.calibration import (
        ChessboardSpec,
        calibrate_camera_imu,
        load_stereo_calibration,
    )

    for name, source in (("--stereo", args.stereo), ("--imu", args.imu)):
        if args.out.resolve() == Path(source).resolve():
            raise ConfigError(f"--out {args.out} is the {name} input; write the camera-IMU "
                              "calibration to another file")
    check_writable(args.out, overwrite=args.force)
    stereo = load_stereo_calibration(args.stereo)
    spec = (ChessboardSpec.parse(args.pattern, args.square_mm) if args.pattern
            else stereo.pattern)
    paths = _glob(args.images, "--images")
    imu = _read_imu_csv(args.imu)
    missing = [p.name for p in paths if p.name not in imu]
    paths = [p for p in paths if p.name in imu]
    if not paths:
        raise ConfigError(f"no image of {args.images!r} has a row in {args.imu}")
    result = calibrate_camera_imu(stereo, [_read_image(p) for p in paths],
                                  [imu[p.name] for p in paths], spec, camera=args.camera,
                                  vertical_lines=args.vertical,
                                  gravity_tolerance=args.gravity_tolerance,
                                  frame_names=[p.name for p in paths])
    out = result.save(args.out, overwrite=args.force)
    if args.plot is not None:
        _plot_camera_imu(result, args.plot)
    rejected = list(result.rejected) + [f"{name}: no IMU reading" for name in missing]
    q = result.quaternion
    print(f"camera-IMU calibration written to {out}")
    print(f"  {len(result.frame_names)} frames used ({args.camera} camera)"
          + (f"; rejected: {'; '.join(rejected)}" if rejected else ""))
    print(f"  rotation IMU -> {args.camera} camera: q = (w {q[0]:.5f}, x {q[1]:.5f}, "
          f"y {q[2]:.5f}, z {q[3]:.5f})")
    print(f"  residual angle per frame: rms {result.rms_deg:.3f} deg, max "
          f"{result.residuals_deg.max():.3f} deg")
    for name, residual in zip(result.frame_names, result.residuals_deg, strict=True):
        print(f"    {name}: {residual:.3f} deg")
    return 0


def _plot_camera_imu(result, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    rotated = result.v_imu @ result.rotation.T
    left.scatter(result.v_cam[:, 0], result.v_cam[:, 2], marker="o", label="camera (vanishing "
                 "point)")
    left.scatter(rotated[:, 0], rotated[:, 2], marker="x", label="IMU, rotated")
    left.set_xlabel("x (right)")
    left.set_ylabel("z (forward)")
    left.set_title("verticals on the unit sphere (top view)")
    left.set_aspect("equal")
    left.legend(fontsize=8)
    x = np.arange(len(result.frame_names))
    right.bar(x, result.residuals_deg)
    right.set_xticks(x, result.frame_names, rotation=60, ha="right", fontsize=7)
    right.set_ylabel("alignment error (deg)")
    right.set_title(f"per frame (rms {result.rms_deg:.3f} deg)")
    fig.suptitle("Camera-IMU calibration (thesis Fig. 4.10)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def add_stereo(procedures: argparse._SubParsersAction) -> None:
    """Add ``impep calibrate stereo``."""
    parser = procedures.add_parser(
        "stereo", help="stereo chessboard calibration (intrinsics, R, T, rectification)",
        description="Stereo calibration (sec. 4.2.3, eq. 4.4): chessboard pairs -> "
                    "intrinsics, distortion, R, T, rectification maps, the rectified "
                    "StereoCameraModel, reprojection errors and sigma_min (eq. 2.19).")
    source = parser.add_argument_group("images (one of)")
    source.add_argument("--pairs", type=Path, metavar="DIR",
                        help="folder of left*/right* images, paired by the rest of the name")
    source.add_argument("--left", metavar="GLOB", help="left images, e.g. 'cal/l_*.png'")
    source.add_argument("--right", metavar="GLOB", help="right images, same order")
    source.add_argument("--side-by-side", metavar="GLOB",
                        help="images holding the left view in the left half, right in right")
    parser.add_argument("--pattern", default="9x6",
                        help="inner corners per row x per column (default 9x6)")
    parser.add_argument("--square-mm", type=float, required=True,
                        help="side of one chessboard square, mm")
    parser.add_argument("--out", type=Path, required=True, metavar="STEREO.json",
                        help="calibration file to write")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing calibration file (default: refuse)")
    parser.add_argument("--no-maps", action="store_true",
                        help="do not write the rectification maps (recomputed on load)")
    parser.add_argument("--plot", type=Path, metavar="PNG",
                        help="also plot the reprojection error per view")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.set_defaults(func=_stereo)


def add_camera_imu(procedures: argparse._SubParsersAction) -> None:
    """Add ``impep calibrate camera-imu``."""
    parser = procedures.add_parser(
        "camera-imu", help="camera-IMU rotation from vertical chessboards (eqs 4.7-4.8)",
        description="Camera-IMU boresight calibration (sec. 4.2.3, eqs 4.7-4.8, Figs "
                    "4.9-4.10): vertical chessboards give the vertical in the camera (vanishing "
                    "point), the IMU at rest gives it by gravity; the best rotation between "
                    "them and the residual angle per frame.")
    parser.add_argument("--stereo", type=Path, required=True, metavar="STEREO.json",
                        help="the stereo calibration (camera intrinsics)")
    parser.add_argument("--images", required=True, metavar="GLOB",
                        help="raw images of the vertical board from --camera")
    parser.add_argument("--imu", type=Path, required=True, metavar="IMU.csv",
                        help="CSV with columns image,ax,ay,az (m/s^2), rows per image averaged")
    parser.add_argument("--camera", choices=("right", "left"), default="right",
                        help="which camera took the images (default right, the thesis's)")
    parser.add_argument("--vertical", choices=("columns", "rows"), default="columns",
                        help="which lines of corners were vertical (default columns: the "
                             "board's rows of squares horizontal)")
    parser.add_argument("--pattern", default=None,
                        help="chessboard inner corners (default: the stereo calibration's)")
    parser.add_argument("--square-mm", type=float, default=25.0,
                        help="square side in mm, with --pattern")
    parser.add_argument("--gravity-tolerance", type=float, default=0.02,
                        help="accepted relative deviation of |a| from g (default 0.02)")
    parser.add_argument("--out", type=Path, required=True, metavar="CAMIMU.json",
                        help="calibration file to write")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing calibration file (default: refuse)")
    parser.add_argument("--plot", type=Path, metavar="PNG",
                        help="also plot the verticals and per-frame residuals (Fig. 4.10)")
    parser.set_defaults(func=_camera_imu)
