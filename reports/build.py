"""Self-contained reports: one HTML file with embedded figures, Markdown, and every PNG.

A :class:`Report` is a title, a few facts about how it was made (:attr:`Report.meta`: the
command, seeds, machine, impep version) and sections of paragraphs, figures and tables.
:func:`write_report` writes it to a folder::

    DIR/report.html      the whole report, figures embedded as base64 PNG (open it anywhere)
    DIR/report.md        the same text and tables, figures linked from figures/
    DIR/figures/*.png    every figure as a file
    DIR/tables/*.csv     every table as a file
    DIR/report.json      meta and the numbers quoted in the text

Four builders make the reports of ``impep report``:

* :func:`thesis_report` -- the model figures of the thesis (Figs 2.14, 2.15, 2.17, 2.18, 4.12,
  5.7) reproduced from the library itself (:mod:`impep.reports.figures`), each next to a sentence
  stating what the thesis shows and what ours shows, with the numbers computed here;
* :func:`session_report` -- one participant of a BIDS dataset: response time lines per trial,
  percent A/B per condition, frame timing (dropped frames);
* :func:`study_report` -- a whole dataset: the thesis's repeated-measures tables
  (:func:`impep.analysis.tables.experiment_tables`) with the thesis-style bar plots of Figs 3.1b-c,
  3.2 and 3.4-3.6, and observer fits (``impep fit observer`` folders): posteriors and the
  posterior predictive against the data;
* :func:`simulation_report` -- an active-perception run folder (``impep simulate``): the map at
  each gaze shift (Figs 4.13-4.16), the gaze time line with the dominating behaviour
  (Fig. 5.10), the stage timings.

Examples
--------
>>> import tempfile, pathlib
>>> import pandas as pd
>>> from matplotlib.figure import Figure
>>> fig = Figure(figsize=(2, 2)); _ = fig.subplots().plot([0, 1], [0, 1])
>>> report = Report("Demo", meta={"seed": 3})
>>> section = report.section("A line", "It goes up.")
>>> section.figure("line", fig, "a rising line")
>>> section.table("numbers", pd.DataFrame({"x": [1, 2]}), "two numbers")
>>> out = write_report(report, pathlib.Path(tempfile.mkdtemp()))
>>> sorted(p.name for p in out.figures), out.html.read_text().count("data:image/png;base64")
(['line.png'], 1)
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from impep.models.errors import ConfigError, DataError
from impep.models.files import check_output_file, check_output_folder

__all__ = [
    "FigureItem",
    "Report",
    "ReportFiles",
    "Section",
    "TableItem",
    "check_output_file",
    "check_output_folder",
    "fit_folder_files",
    "session_report",
    "simulation_report",
    "study_report",
    "thesis_report",
    "write_report",
]


# ================================================================================ model
@dataclass
class FigureItem:
    """A figure of a report: a Matplotlib Figure (or ready PNG bytes) and its caption."""

    name: str
    figure: Any
    caption: str = ""


@dataclass
class TableItem:
    """A table of a report."""

    name: str
    frame: pd.DataFrame
    caption: str = ""
    note: str = ""


@dataclass
class Section:
    """A titled part of a report: paragraphs, then figures, then tables, in the order added."""

    title: str
    items: list = field(default_factory=list)

    def text(self, paragraph: str) -> Section:
        """Add a paragraph (plain text; ``**bold**`` is kept as emphasis)."""
        self.items.append(("text", paragraph))
        return self

    def figure(self, name: str, figure, caption: str = "") -> None:
        """Add a figure; ``name`` is its file stem (letters, digits, ``-`` and ``_``)."""
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
            raise ConfigError(f"figure name must be letters, digits, '-', '_' or '.', got "
                              f"{name!r}")
        self.items.append(("figure", FigureItem(name, figure, caption)))

    def table(self, name: str, frame: pd.DataFrame, caption: str = "", note: str = "") -> None:
        """Add a table (written to ``tables/<name>.csv`` too)."""
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
            raise ConfigError(f"table name must be letters, digits, '-', '_' or '.', got "
                              f"{name!r}")
        self.items.append(("table", TableItem(name, frame, caption, note)))


@dataclass
class Report:
    """A report: title, meta (how it was made) and sections."""

    title: str
    meta: dict = field(default_factory=dict)
    intro: list[str] = field(default_factory=list)
    sections: list[Section] = field(default_factory=list)
    numbers: dict = field(default_factory=dict)

    def section(self, title: str, *paragraphs: str) -> Section:
        """Append a section with optional opening paragraphs and return it."""
        section = Section(title)
        for paragraph in paragraphs:
            section.text(paragraph)
        self.sections.append(section)
        return section


@dataclass(frozen=True)
class ReportFiles:
    """Paths written by :func:`write_report`."""

    folder: Path
    html: Path
    markdown: Path
    json: Path
    figures: tuple[Path, ...]
    tables: tuple[Path, ...]


# ======================================================================= output paths
_CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; max-width: 1100px;
       margin: 2em auto; padding: 0 1em; color: #222; line-height: 1.45; }
h1 { border-bottom: 2px solid #444; padding-bottom: .2em; }
h2 { border-bottom: 1px solid #ccc; padding-bottom: .15em; margin-top: 2em; }
figure { margin: 1.2em 0; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: .9em; color: #555; }
table { border-collapse: collapse; font-size: .85em; margin: .6em 0 1.4em; }
th, td { border: 1px solid #ccc; padding: .2em .5em; text-align: right; }
th { background: #f2f2f2; }
td.text, th.text { text-align: left; }
.meta { font-size: .85em; color: #555; }
.meta td { text-align: left; }
p.note { font-size: .9em; color: #444; font-style: italic; }
"""


def write_report(report: Report, out: str | Path) -> ReportFiles:
    """Write ``report`` as HTML (figures embedded), Markdown, PNG and CSV files under ``out``.

    Returns
    -------
    ReportFiles
    """
    out = Path(out)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    (out / "tables").mkdir(parents=True, exist_ok=True)
    figures: list[Path] = []
    tables: list[Path] = []
    names: set[str] = set()
    html_parts = [f"<h1>{_inline(report.title)}</h1>", _meta_html(report.meta)]
    md_parts = [f"# {report.title}", "", _meta_markdown(report.meta), ""]
    for paragraph in report.intro:
        html_parts.append(f"<p>{_inline(paragraph)}</p>")
        md_parts += [paragraph, ""]
    for section in report.sections:
        html_parts.append(f"<h2>{_inline(section.title)}</h2>")
        md_parts += [f"## {section.title}", ""]
        for kind, item in section.items:
            if kind == "text":
                html_parts.append(f"<p>{_inline(item)}</p>")
                md_parts += [item, ""]
            elif kind == "figure":
                if item.name in names:
                    raise ConfigError(f"two figures are named {item.name!r}")
                names.add(item.name)
                png = _png_bytes(item.figure)
                path = out / "figures" / f"{item.name}.png"
                path.write_bytes(png)
                figures.append(path)
                data = base64.b64encode(png).decode("ascii")
                html_parts.append(
                    f'<figure><img alt="{html.escape(item.name)}" '
                    f'src="data:image/png;base64,{data}"><figcaption>'
                    f"{_inline(item.caption)}</figcaption></figure>")
                md_parts += [f"![{item.caption or item.name}](figures/{item.name}.png)", ""]
                if item.caption:
                    md_parts += [f"*{item.caption}*", ""]
            else:
                path = out / "tables" / f"{item.name}.csv"
                item.frame.to_csv(path, index=False)
                tables.append(path)
                if item.caption:
                    html_parts.append(f"<p><b>{_inline(item.caption)}</b></p>")
                    md_parts += [f"**{item.caption}**", ""]
                html_parts.append(_table_html(item.frame))
                md_parts += [_table_markdown(item.frame), ""]
                if item.note:
                    html_parts.append(f'<p class="note">{_inline(item.note)}</p>')
                    md_parts += [f"*{item.note}*", ""]
    document = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
                f"<title>{html.escape(report.title)}</title><style>{_CSS}</style></head>"
                "<body>\n" + "\n".join(html_parts) + "\n</body></html>\n")
    html_path = out / "report.html"
    html_path.write_text(document, encoding="utf-8")
    md_path = out / "report.md"
    md_path.write_text("\n".join(md_parts).rstrip() + "\n", encoding="utf-8")
    json_path = out / "report.json"
    json_path.write_text(json.dumps({"title": report.title, "meta": report.meta,
                                     "numbers": report.numbers}, indent=2,
                                    default=_json_default) + "\n", encoding="utf-8")
    return ReportFiles(out, html_path, md_path, json_path, tuple(figures), tuple(tables))


def _png_bytes(figure) -> bytes:
    if isinstance(figure, bytes | bytearray):
        return bytes(figure)
    if isinstance(figure, Path):
        return figure.read_bytes()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110)
    return buffer.getvalue()


def _inline(text: str) -> str:
    escaped = html.escape(str(text))
    return re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", escaped)


def _cell(value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if isinstance(value, bool | np.bool_):
        return "yes" if value else "no"
    if isinstance(value, int | np.integer):
        return str(int(value))
    if isinstance(value, float | np.floating):
        v = float(value)
        if v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e5):
            return f"{v:.3g}"
        return f"{v:.4g}"
    if value is pd.NA:
        return ""
    return str(value)


def _table_html(frame: pd.DataFrame) -> str:
    head = "".join(f'<th class="{"text" if _is_text(frame[c]) else ""}">'
                   f"{html.escape(str(c))}</th>" for c in frame.columns)
    rows = []
    for row in frame.itertuples(index=False):
        cells = "".join(f'<td class="{"text" if isinstance(v, str) else ""}">'
                        f"{html.escape(_cell(v))}</td>" for v in row)
        rows.append(f"<tr>{cells}</tr>")
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(rows)}</tbody></table>"


def _is_text(column: pd.Series) -> bool:
    return not (pd.api.types.is_numeric_dtype(column) or pd.api.types.is_bool_dtype(column))


def _table_markdown(frame: pd.DataFrame) -> str:
    header = "| " + " | ".join(str(c) for c in frame.columns) + " |"
    rule = "|" + "---|" * len(frame.columns)
    rows = ["| " + " | ".join(_cell(v).replace("|", "/") for v in row) + " |"
            for row in frame.itertuples(index=False)]
    return "\n".join([header, rule, *rows])


def _meta_html(meta: Mapping) -> str:
    rows = "".join(f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(_meta_value(v))}</td>"
                   f"</tr>" for k, v in meta.items())
    return f'<table class="meta">{rows}</table>'


def _meta_markdown(meta: Mapping) -> str:
    return "\n".join(f"- **{k}**: {_meta_value(v)}" for k, v in meta.items())


def _meta_value(value) -> str:
    if isinstance(value, Mapping):
        return ", ".join(f"{k}={_meta_value(v)}" for k, v in value.items())
    if isinstance(value, list | tuple):
        return ", ".join(_meta_value(v) for v in value)
    return _cell(value)


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, pd.DataFrame):
        return value.to_dict(orient="records")
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def _base_meta(command: str, **extra) -> dict:
    from importlib.metadata import PackageNotFoundError, version

    from impep.reports.bench import machine_info

    try:
        impep_version = version("impep")
    except PackageNotFoundError:  # pragma: no cover - running from an uninstalled tree
        impep_version = "0+unknown"
    info = machine_info()
    return {"command": command, "created": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
            "impep": impep_version,
            "machine": f"{info.get('cpu_model', info.get('processor', '?'))}, "
                       f"{info.get('cpu_count')} cores, JAX {info.get('jax')} "
                       f"({info.get('jax_backend')})", **extra}


def _f(value: float, digits: int = 3) -> str:
    """A number for a sentence: ``digits`` significant digits, no trailing noise."""
    if value is None or not math.isfinite(float(value)):
        return "n/a"
    value = float(value)
    if value == 0:
        return "0"
    magnitude = math.floor(math.log10(abs(value)))
    if magnitude < -3:
        return f"{value:.{digits - 1}e}"
    decimals = max(0, digits - 1 - magnitude)
    return f"{value:.{decimals}f}"


# ======================================================================== thesis report
def thesis_report(out: str | Path, *, quick: bool = False, seed: int = 0,
                  progress: Callable[[str], None] | None = None) -> ReportFiles:
    """Reproduce the thesis's model figures from the library and write the report.

    Parameters
    ----------
    out : str or Path
        Output folder.
    quick : bool
        Fewer map sizes and repeats for Fig. 4.12 (about a minute less).
    seed : int
        Seed of every random draw (noise, calibration positions, particle filter).
    progress : callable or None
        Called with a line of text as each figure starts.

    Returns
    -------
    ReportFiles

    Raises
    ------
    DataError
        If ``out`` cannot be written (checked before any figure is computed).
    """
    from impep.reports import figures as F

    out = check_output_folder(out)
    say = progress or (lambda text: None)
    started = time.perf_counter()
    report = Report("impep: the thesis's model figures, reproduced",
                    meta=_base_meta("impep report thesis", seed=seed, quick=quick))
    report.intro.append(
        "Each figure below is computed by impep's model library (models.*) at the time of "
        "writing, not copied from the thesis (Ferreira 2010). Beside each: what the thesis "
        "shows, and what the same computation gives here, with the numbers read off the "
        "computed arrays. Figure and equation numbers refer to the thesis.")

    say("Fig. 2.14: direct vision sensor model")
    data = F.compute_direct_vision()
    f = data["facts"]
    d, g = f["dirac"], f["gaussian"]
    report.numbers["fig_2_14"] = f
    section = report.section("Fig. 2.14 -- the direct vision sensor model")
    section.figure("fig-2-14-direct-vision-model", F.fig_direct_vision(data),
                   "P(Z | O_C C) for [C = 14], P_Empty = 0.9, N = 40, rho 1-11 m; top: ideal "
                   "(Dirac) elementary model, bottom: Gaussian, sigma_rho = 1 mm.")
    section.text(
        "**Thesis:** for Z << 14 the two likelihoods are equal; at Z = 14, P(Z | [O_C = 1]) "
        ">> P(Z | [O_C = 0]); for Z >> 14, P(Z | [O_C = 1]) is about 0 while "
        "P(Z | [O_C = 0]) > 0 (cells behind an occupied cell are occluded); the ideal model "
        "aggregates completely at Z = 14.")
    section.text(
        f"**Ours:** ideal model: P(Z = 14 | O = 1) = {_f(d['at_cell_occupied'], 4)} against "
        f"P(Z = 14 | O = 0) = {_f(d['at_cell_empty'])}; the largest difference of the two "
        f"for Z < 14 is {_f(d['max_difference_before'])}; a reading beyond cell 14 has "
        f"probability {_f(d['beyond_occupied'])} if the cell is occupied and "
        f"{_f(d['beyond_empty'], 4)} if it is empty (plus {_f(d['no_detection_empty'], 3)} "
        f"for no detection). Gaussian model: {_f(g['at_cell_occupied'], 4)} against "
        f"{_f(g['at_cell_empty'])} at Z = 14, at most {_f(g['max_difference_before'])} apart "
        f"before it, and {_f(g['beyond_occupied'])} against {_f(g['beyond_empty'], 4)} "
        "beyond: the same four properties.")

    say("Fig. 2.15: inference along a line of sight")
    data = F.compute_line_of_sight()
    report.numbers["fig_2_15"] = [{k: v for k, v in c.items() if np.ndim(v) == 0}
                                  for c in data["cases"]]
    section = report.section("Fig. 2.15 -- inference along a line of sight")
    section.figure("fig-2-15-line-of-sight", F.fig_line_of_sight(data),
                   "P([O_C = 1] | Z) after one reading (red) and the Gaussian elementary model "
                   "of the reading's cell (blue), N = 40, rho 1-11 m, P_Empty = 0.9, prior 0.5.")
    section.text(
        "**Thesis:** for a depth reading, cells much closer than it are most probably empty, "
        "the reading's cell most probably occupied, and cells far behind it keep their prior "
        "(no evidence reaches them: Elfes's occupancy-grid effects), with the softness set by "
        "sigma_rho and the logarithmic partition of depth (top: sigma_rho = 20 mm at 1.2 m; "
        "middle and bottom: 100 mm at 2 m and 5 m).")
    parts = []
    for case in data["cases"]:
        parts.append(
            f"sigma_rho = {_f(case['sigma_rho'] * 1e3)} mm at {_f(case['distance'])} m "
            f"(cell {case['reading'] + 1}): P(O) at most {_f(case['front_max'])} in front "
            f"(cells ending more than 3 sigma before the reading), {_f(case['at_reading'])} "
            f"at the reading's cell, and within {_f(case['behind_departure'])} of the prior "
            f"0.5 behind; {case['n_above_0_6']} cell(s) above 0.6")
    section.text("**Ours:** " + "; ".join(parts) + ". The 100 mm reading at 2 m spreads over "
                 "several of the narrow cells near the head, the same spread at 5 m stays in "
                 "one wide cell -- the effect of the logarithmic partition.")

    say("Fig. 2.17: binaural localisation (calibrating the simulated head, ~30 s)")
    data = F.compute_binaural_localisation(seed=seed)
    f = data["facts"]
    report.numbers["fig_2_17"] = f
    section = report.section("Fig. 2.17 -- binaural localisation and front-back confusion")
    section.figure("fig-2-17-binaural-localisation", F.fig_binaural_localisation(data),
                   "One BVM inference step from a 0.5 s noise snippet at rho = 1.32 m, "
                   "theta = 36 deg, phi = 20 deg, through the binaural processor and sensor "
                   "model; cells with P(O) > 0.75, and the directions (theta, phi) and "
                   "(180 deg - theta, phi).")
    section.text(
        "**Thesis:** after one step the cells with P(O) > 0.75 gather along the source's "
        "direction and, as strongly, along the mirrored direction (180 deg - theta, phi): "
        "interaural cues cannot tell front from back without pinnae or head rotation; with "
        "theta >> 0 the thesis's head also gave some elevation and distance precision.")
    section.text(
        f"**Ours:** {f['n_above']} cells exceed 0.75; {_f(100 * f['fraction_front'])} % of "
        f"them are in front of the head and the rest behind, and the largest P(O) within 15 "
        f"deg of the true direction ({_f(f['max_near_true'])}) equals the largest within 15 "
        f"deg of the mirrored one ({_f(f['max_near_mirror'])}): the front-back confusion. "
        f"Their lateral angle asin(sin theta cos phi) is {_f(f['lateral_mean_deg'])} +- "
        f"{_f(f['lateral_sd_deg'])} deg against the source's {_f(f['lateral_true_deg'])} deg "
        f"(measured ITD {_f(f['itd_us'])} us), so the cells lie on the source's cone of "
        "confusion. Unlike the thesis's head, the simulated spherical head has no "
        "elevation or distance cue (its ILD depends on the lateral angle only and the "
        "calibration is distance-free), so the cells spread along that cone and over every "
        f"distance; the sound-source MAP cell is at theta = {_f(f['map_theta_deg'])} deg, "
        f"phi = {_f(f['map_phi_deg'])} deg. Calibration: "
        f"{f['n_calibration_vectors']} vectors, seed {seed}.")

    say("Fig. 2.18: vestibular yaw and pitch")
    data = F.compute_vestibular(seed=seed)
    f = data["facts"]
    report.numbers["fig_2_18"] = f
    section = report.section("Fig. 2.18 -- vestibular sensing (particle filter)")
    section.figure("fig-2-18-vestibular", F.fig_vestibular(data),
                   "Yaw (top) and pitch (bottom) of a head turning on synthetic IMU data at "
                   "100 Hz (gyro bias "
                   + ", ".join(f"{_f(b)}" for b in f["gyro_bias_deg_s"]) + " deg/s): truth, "
                   "the Bayesian filter (200 particles, sigma_A = 0.3 m/s^2, sigma_Omega = 1 "
                   "rad/s; band: 2 particle SDs) and plain gyro integration.")
    section.text(
        "**Thesis:** the Bayesian filter's yaw accumulates some drift (the Xsens firmware, "
        "with magnetometers, does slightly better), while in pitch gravity bounds the "
        "accumulated drift (200 particles, sigma_A = 0.3 m/s^2, sigma_Omega = 1 rad/s).")
    section.text(
        f"**Ours:** yaw RMS error {_f(f['rms_yaw_deg'])} deg (gyro integration alone "
        f"{_f(f['rms_yaw_gyro_deg'])} deg), ending {_f(f['final_yaw_error_deg'])} deg off "
        f"after {_f(f['duration_s'])} s: yaw drifts, as nothing observes it. Pitch RMS error "
        f"{_f(f['rms_pitch_deg'])} deg against {_f(f['rms_pitch_gyro_deg'])} deg for gyro "
        f"integration, ending {_f(f['final_pitch_error_deg'])} deg off against "
        f"{_f(f['final_pitch_error_gyro_deg'])} deg: the accelerometer's view of gravity "
        f"bounds the pitch drift. Seed {seed}.")

    say("Fig. 5.7: Beta distributions of the hierarchy")
    data = F.compute_hierarchy_betas()
    report.numbers["fig_5_7"] = {"params": data["params"], **data["facts"]}
    section = report.section("Fig. 5.7 -- the Beta distributions of the hierarchy")
    section.figure("fig-5-7-hierarchy-betas", F.fig_hierarchy_betas(data),
                   "Densities of the baseline Beta likelihoods of every level, from "
                   "impep.models.hierarchy.HierarchyParams().")
    shapes = data["params"]
    ratios = data["facts"]["ratio_095_05"]
    ranking = sorted(ratios, key=ratios.get, reverse=True)
    section.text(
        "**Thesis:** alpha_U = 1, beta_U = 0.92 (active exploration); alpha_Q = 1 and beta_Q = "
        "0.01 (auditory saliency), 0.6 (face detection), 0.85 (optical flow); alpha_R = 0.8, "
        "beta_R = 1 (inhibition of return) -- chosen to put socially oriented behaviours "
        "first (sec. 5.4).")
    section.text(
        "**Ours:** the library's baseline is "
        + "; ".join(f"{lvl} Beta({_f(a)}, {_f(b)})" for lvl, (a, b) in shapes.items())
        + ". The density ratio p(0.95) / p(0.5), how much more a level favours a cell where "
        "its variable is high, ranks the levels "
        + " > ".join(f"{lvl} ({_f(ratios[lvl])})" for lvl in ranking)
        + ": auditory saliency and faces first, inhibition of return (ratio below 1: it "
        "favours low R_C, cells away from the last fixation) last.")

    say("Fig. 4.12: processing times against N (measured now)")
    n_values = (5, 8, 10) if quick else (5, 6, 7, 8, 9, 10, 11)
    data = F.compute_processing_times(n_values, (2.0, 1.0), repeats=3 if quick else 7,
                                      seed=seed, progress=lambda text: say(f"  {text}"))
    rows = data["rows"]
    report.numbers["fig_4_12"] = rows.to_dict(orient="records")
    section = report.section("Fig. 4.12 -- BVM processing times against N")
    section.figure("fig-4-12-processing-times", F.fig_processing_times(data),
                   f"Median time per call of each activity of Fig. 4.5 on this machine (JAX "
                   f"{data['backend']}), dtheta = {data['d_theta_deg']:g} deg; error bars: "
                   "interquartile range.")
    table = rows.pivot_table(index=["d_phi_deg", "n_distance", "cells"], columns="activity",
                             values="median_ms").reset_index()
    table["sum_ms"] = table[[c for c in ("bvm", "vision", "audition", "exploration", "gaze")
                             if c in table]].sum(axis=1)
    table["rate_hz"] = 1e3 / table["sum_ms"]
    section.table("fig-4-12-processing-times", table,
                  "Median ms per call by activity (sum: one loop step without the front-ends)")
    section.text(
        "**Thesis:** on an NVIDIA 9800 GTX, BVM filter time grows roughly exponentially with "
        "N while the other activities grow about linearly; the full active exploration "
        "system ran at 6 to 10 Hz, and the full hierarchy at about 5 Hz for N = 10, 1 x 2 deg "
        "cells (there, limited by the stereovision unit).")
    low, high = int(rows["n_distance"].min()), int(rows["n_distance"].max())
    coarse = float(rows["d_phi_deg"].max())
    growth = []
    for name in ("bvm", "vision", "exploration", "gaze"):
        part = rows[(rows["activity"] == name) & (rows["d_phi_deg"] == coarse)].set_index(
            "n_distance")["median_ms"]
        if low in part and high in part and part[low] > 0:
            growth.append(f"{name} x{_f(part[high] / part[low], 2)}")
    at_10 = table[(table["d_phi_deg"] == coarse)].set_index("n_distance")
    closest = min(at_10.index, key=lambda n: abs(n - 10))
    section.text(
        f"**Ours:** from N = {low} to {high} at dphi = {coarse:g} deg the times grow "
        + ", ".join(growth)
        + f" (cells x{_f(high / low, 2)}); at N = {closest}, {data['d_theta_deg']:g} x "
        f"{coarse:g} deg cells, one step of "
        f"BVM filter, vision and audition sensor models, exploration and gaze posterior "
        f"takes {_f(at_10.loc[closest, 'sum_ms'])} ms ({_f(at_10.loc[closest, 'rate_hz'])} "
        f"Hz) on JAX {data['backend']}. Times were measured while this report ran "
        "(other work on the machine slows them); `impep bench` times the kernels more "
        "carefully.")

    elapsed = time.perf_counter() - started
    report.meta["elapsed_s"] = round(elapsed, 1)
    say(f"done in {elapsed:.0f} s")
    return write_report(report, out)


# ======================================================================= session report
def _labels(report_kind: str) -> dict[str, str]:
    if report_kind == "audio_direction":
        return {"A": "A: right-to-left (leftward, Q)", "B": "B: left-to-right (rightward, P)"}
    if report_kind == "visual_coherence":
        return {"A": "A: coherent (Q)", "B": "B: incoherent (P)"}
    return {"A": "A", "B": "B"}


def _participant_label(participant: str) -> str:
    label = str(participant)
    return label if label.startswith("sub-") else f"sub-{label}"


def session_report(dataset: str | Path, participant: str, out: str | Path, *,
                   session: str | None = None) -> ReportFiles:
    """One participant's session(s): response time lines, percent A/B, frame timing.

    Parameters
    ----------
    dataset : str or Path
        BIDS dataset root (written by ``impep run``).
    participant : str
        Label, with or without ``sub-``.
    out : str or Path
        Output folder.
    session : str or None
        Only this session (all of the participant's sessions when None).

    Raises
    ------
    DataError
        If ``out`` cannot be written (checked first), or the dataset cannot be read or
        holds no trial of the participant.
    """
    from impep.analysis.load import load_dataset
    from impep.reports import figures as F

    out = check_output_folder(out)
    data = load_dataset(dataset)
    label = _participant_label(participant)
    trials = data.trials[data.trials["participant_id"] == label]
    intervals = data.intervals[data.intervals["participant_id"] == label]
    if session is not None:
        trials = trials[trials["session"].astype(str) == str(session)]
        intervals = intervals[intervals["session"].astype(str) == str(session)]
    if trials.empty:
        known = sorted(data.trials["participant_id"].unique())
        raise DataError(f"no trials of {label}"
                        + (f" in session {session}" if session is not None else "")
                        + f"; participants: {', '.join(known) or 'none'}",
                        path=str(data.root))
    report = Report(f"impep session report: {label}",
                    meta=_base_meta("impep report session", dataset=str(data.root),
                                    participant=label,
                                    session=session or "all"))
    people = data.participants[data.participants["participant_id"] == label]
    if not people.empty:
        row = people.iloc[0]
        who = str(row.get("observer", "n/a"))
        report.intro.append(f"Participant {label}: observer {who}"
                            + (f", observer seed {row.get('observer_seed')}"
                               if str(row.get("observer_seed")) not in ("<NA>", "nan") else "")
                            + f". {len(trials)} trials in {trials['task'].nunique()} task(s).")
        report.meta["observer"] = who
    seeds = sorted(set(pd.to_numeric(trials["trial_seed"], errors="coerce").dropna()
                       .astype("int64").tolist()))
    report.meta["trial_seeds"] = f"{len(seeds)} distinct (in the beh.tsv files)"
    for (ses, task), group in trials.groupby(["session", "task"], sort=True):
        kind = str(group["report"].iloc[0])
        labels = _labels(kind)
        spans = intervals[(intervals["session"] == ses) & (intervals["task"] == task)]
        section = report.section(f"ses-{ses} task-{task}")
        backend = ", ".join(sorted(group["backend"].astype(str).unique()))
        protocol = ", ".join(sorted(group["protocol"].astype(str).unique()))
        section.text(f"{len(group)} trials in {group['run'].nunique()} run(s), protocol "
                     f"{protocol}, backend {backend}; report: {kind} ({labels['A']}, "
                     f"{labels['B']}).")
        stem = f"ses-{ses}_task-{task}"
        section.figure(f"{stem}_timelines",
                       F.fig_response_timelines(spans, group, labels=labels,
                                                title=f"{label} {task}: response time lines"),
                       "One row per trial (run r, trial t, condition): the answer held at "
                       "each moment of the stimulus.")
        section.figure(f"{stem}_percent",
                       F.fig_percent_by_condition(group, labels=labels,
                                                  title=f"{label} {task}: percent of the "
                                                        "trial per answer"),
                       "Mean percent of the trial in each answer, per condition.")
        summary = group.groupby("condition", sort=True).agg(
            trials=("trial", "size"),
            percent_a=("percent_a", "mean"), percent_b=("percent_b", "mean"),
            percent_none=("percent_none", "mean"), switches=("switches", "mean"),
            first_response_s=("first_response", "mean")).reset_index()
        section.table(f"{stem}_conditions", summary, "Per condition (means over trials)")
        dropped = pd.to_numeric(group["dropped_frames"], errors="coerce")
        if dropped.notna().any():
            flagged = group["frame_timing"].astype(str).value_counts().to_dict()
            section.text(
                f"Frame timing: {int(dropped.sum())} dropped frames in {len(group)} trials "
                f"(at most {int(dropped.max())} in one trial); longest frame interval "
                f"{_f(1e3 * pd.to_numeric(group['frame_interval_max'], errors='coerce').max())}"
                f" ms; frame_timing flags: "
                + ", ".join(f"{k} x{v}" for k, v in flagged.items()) + ".")
            section.figure(f"{stem}_frames",
                           F.fig_frame_timing(group, title=f"{label} {task}: frame timing"),
                           "Dropped frames per trial (bars) and the longest frame interval.")
        else:
            section.text(f"Frame timing: not measured (backend {backend} shows no frames), "
                         "so there are no dropped frames to report.")
    return write_report(report, out)


# ========================================================================= study report
def _kind(task: str, protocol: str | None, trials: pd.DataFrame) -> str:
    label = f"{protocol or ''} {task}".lower().replace("-", "")
    if "visualonauditory" in label:
        return "visual-on-auditory"
    if "auditoryonvisual" in label:
        return "auditory-on-visual"
    if "plaid" in label or "exp3" in label:
        return "plaid"
    if "exp1" in label or "exp2" in label or "prerun" in label or "aperture" in label:
        return "aperture"
    if (trials["report"].astype(str) == "audio_direction").all():
        return "visual-on-auditory"
    return "generic"


def _means(trials: pd.DataFrame, dv: str, by: Sequence[str]) -> pd.DataFrame:
    from impep.analysis.metrics import subject_means

    return subject_means(trials, dv, list(by), "participant_id")


def study_report(dataset: str | Path, out: str | Path, *,
                 fits: Sequence[str | Path] = ()) -> ReportFiles:
    """The dataset's analyses: rm-ANOVA tables, thesis-style bar plots and observer fits.

    Parameters
    ----------
    dataset : str or Path
        BIDS dataset root.
    out : str or Path
        Output folder.
    fits : sequence of str or Path
        Output folders of ``impep fit observer``. Only the files the fit's ``fit.json`` names
        are shown (:func:`fit_folder_files`): ``subjects.csv``, ``posterior_predictive.csv``,
        and ``population.csv``, ``recovery.csv`` and the trace/corner PNGs when that fit made
        them, never what an earlier fit left in the same folder.

    Raises
    ------
    DataError
        If the output folder cannot be written, the dataset has no trials, or a fit folder
        lacks ``fit.json`` or a file it lists (all checked before any analysis).
    """
    from impep.analysis.load import load_dataset
    from impep.analysis.metrics import add_direction_index
    from impep.analysis.tables import experiment_tables
    from impep.reports import figures as F

    out = check_output_folder(out)
    fit_files = [(Path(folder), *fit_folder_files(folder)) for folder in fits]
    data = load_dataset(dataset)
    trials = data.trials.copy()
    if trials.empty:
        raise DataError("no trials in the dataset", path=str(data.root))
    for column in ("orientation", "visual_direction", "audio_motion"):
        trials[column] = trials[column].astype("string").fillna("none").astype(str)
    report = Report("impep study report",
                    meta=_base_meta("impep report study", dataset=str(data.root),
                                    fits=[str(f) for f in fits]))
    counts = trials.groupby("task").agg(participants=("participant_id", "nunique"),
                                        trials=("trial", "size")).reset_index()
    report.intro.append(f"{trials['participant_id'].nunique()} participants, "
                        f"{len(trials)} trials in {len(counts)} tasks. Bars: mean of the "
                        "subjects' means per condition +- SEM across subjects, subjects as "
                        "dots, as in the thesis's Figs 3.1-3.6; the tests are the thesis's "
                        "repeated-measures GLMs (analysis.glm), each beside the thesis's "
                        "values.")
    observers = data.participants.get("observer")
    if observers is not None and len(observers):
        report.meta["observers"] = ", ".join(sorted(set(observers.astype(str))))
    section = report.section("Dataset")
    section.table("tasks", counts, "Trials per task")
    tables = experiment_tables(data)
    by_task: dict[str, list] = {}
    for table in tables:
        by_task.setdefault(table.task, []).append(table)
    for task in data.tasks:
        part = trials[trials["task"] == task]
        kind = _kind(task, data.protocol_name(task), part)
        section = report.section(f"task-{task}")
        _study_figures(section, task, kind, part, F, add_direction_index)
        for table in by_task.get(task, []):
            section.table(table.name, table.frame, table.title,
                          note=f"Thesis: {table.thesis}" if table.thesis else "")
    for folder, record, files in fit_files:
        _fit_section(report, folder, record, files, F)
    return write_report(report, out)


_DIRECTIONS = ["left", "right", "up", "down"]


def _study_figures(section: Section, task: str, kind: str, part: pd.DataFrame, F,
                   add_direction_index) -> None:
    if kind == "aperture":
        means = _means(part, "percent_a", ["orientation"])
        order = sorted(means["orientation"].unique(), key=_angle_separation)
        section.figure(f"{task}_orientation",
                       F.fig_condition_bars(means, "orientation", "percent_a", order=order,
                                            title=f"{task}: coherence by grating angle "
                                                  "(Fig. 3.1b)",
                                            ylabel="% coherent time", ylim=(0, 100)),
                       "Percent coherent time per grating-angle condition (Fig. 3.1b).")
        ambiguous = part[part["orientation"].isin(("-45/-23", "-45/+23", "-23/+45",
                                                   "-45/+45"))]
        ambiguous = ambiguous if len(ambiguous) else part
        means = _means(ambiguous, "percent_a", ["visual_direction"])
        section.figure(f"{task}_direction",
                       F.fig_condition_bars(means, "visual_direction", "percent_a",
                                            order=_DIRECTIONS,
                                            title=f"{task}: coherence by direction, "
                                                  "ambiguous angles",
                                            ylabel="% coherent time", ylim=(0, 100)),
                       "Percent coherent time per global motion direction, most ambiguous "
                       "angles (sec. 3.2.1).")
        directions = set(part["visual_direction"])
        if {"left", "right"} & directions and {"up", "down"} & directions:
            axis = ambiguous.assign(axis=np.where(
                ambiguous["visual_direction"].isin(("left", "right")), "horizontal",
                "vertical"))
            means = _means(axis, "percent_a", ["axis"])
            section.figure(f"{task}_axis",
                           F.fig_condition_bars(means, "axis", "percent_a",
                                                order=["horizontal", "vertical"],
                                                title=f"{task}: horizontal vs vertical "
                                                      "(Fig. 3.1c)",
                                                ylabel="% coherent time", ylim=(0, 100)),
                           "Percent coherent time for motion along the horizontal and the "
                           "vertical axis (Fig. 3.1c).")
    elif kind == "plaid":
        means = _means(part, "percent_a", ["visual_direction"])
        section.figure(f"{task}_direction",
                       F.fig_condition_bars(means, "visual_direction", "percent_a",
                                            order=_DIRECTIONS,
                                            title=f"{task}: plaid coherence by direction "
                                                  "(Fig. 3.2)",
                                            ylabel="% coherent time", ylim=(0, 100)),
                       "Percent coherent time per plaid motion direction (Fig. 3.2).")
    elif kind == "visual-on-auditory":
        indexed = add_direction_index(part)
        means = _means(indexed, "direction_index", ["visual_direction"])
        section.figure(f"{task}_visual_context",
                       F.fig_condition_bars(means, "visual_direction", "direction_index",
                                            order=["left", "none", "right"],
                                            title=f"{task}: visual context on auditory "
                                                  "motion (Fig. 3.4)",
                                            ylabel="(%L - %R) / (%L + %R) audio",
                                            ylim=(-1, 1)),
                       "Normalised auditory direction index per visual context (Fig. 3.4).")
        with_vision = indexed[indexed["visual_direction"] != "none"]
        if with_vision["orientation"].nunique() >= 2:
            means = _means(with_vision, "direction_index", ["orientation"])
            section.figure(f"{task}_orientation",
                           F.fig_condition_bars(means, "orientation", "direction_index",
                                                title=f"{task}: local orientation control "
                                                      "(Fig. 3.5)",
                                                ylabel="(%L - %R) / (%L + %R) audio",
                                                ylim=(-1, 1)),
                           "The same index per local grating orientation (Fig. 3.5); each "
                           "subject saw their most ambiguous orientation.")
    elif kind == "auditory-on-visual":
        means = _means(part, "percent_a", ["audio_motion"])
        section.figure(f"{task}_auditory_context",
                       F.fig_condition_bars(means, "audio_motion", "percent_a",
                                            order=["lr", "none", "rl"],
                                            title=f"{task}: auditory context on visual "
                                                  "coherence (Fig. 3.6)",
                                            ylabel="% coherent time", ylim=(0, 100)),
                       "Percent coherent time per auditory context (Fig. 3.6).")
    else:
        means = _means(part, "percent_a", ["condition"])
        section.figure(f"{task}_conditions",
                       F.fig_condition_bars(means, "condition", "percent_a",
                                            title=f"{task}: percent A by condition",
                                            ylabel="% A time", ylim=(0, 100)),
                       "Percent of the trial answered A per condition.")


def _angle_separation(label: str) -> tuple[float, str]:
    try:
        a, b = (float(x) for x in str(label).split("/"))
    except ValueError:
        return (math.inf, str(label))
    return (abs(a - b), str(label))


#: What ``impep fit observer`` writes besides ``fit.json``, for fit.json files without a
#: ``files`` list (written before the list existed): ``(name, condition on fit.json)``.
_LEGACY_FIT_FILES = (
    ("subjects.csv", lambda r: True),
    ("posterior_predictive.csv", lambda r: True),
    ("population.csv", lambda r: bool(r.get("hierarchical"))),
    ("population_trace.png", lambda r: bool(r.get("hierarchical"))),
    ("population_corner.png", lambda r: bool(r.get("hierarchical"))),
    ("recovery.csv", lambda r: bool(r.get("hierarchical")) and "population_covered" in r),
    ("recovery.json", lambda r: bool(r.get("hierarchical")) and "recovery" in r),
)


def _read_optional_csv(path: Path, files: Sequence[str]) -> pd.DataFrame | None:
    """A table the fit may have left out (or written empty): None when absent or empty."""
    if path.name not in files:
        return None
    try:
        table = pd.read_csv(path)
    except pd.errors.EmptyDataError:
        return None
    return None if table.empty else table


def fit_folder_files(folder: str | Path) -> tuple[dict, tuple[str, ...]]:
    """The ``fit.json`` of an ``impep fit observer`` folder and the files that fit wrote.

    A folder can be reused by several fits; files an earlier fit wrote (a population table
    after a ``--no-hierarchical`` refit, the plots of another first subject) must not be
    presented as this fit's. The fit's ``fit.json`` is the authority:

    * with a ``files`` list (names relative to the folder), exactly those files, each of
      which must exist;
    * without one (fit.json written before the list existed), the files that fit's options
      imply: ``subjects.csv`` and ``posterior_predictive.csv``; ``population.csv``, the
      population trace/corner plots and, for a recovery, ``recovery.csv``/``recovery.json``
      when it was hierarchical; ``sub-<first subject>_trace.png``/``_corner.png``. Those that
      are missing are left out.

    Parameters
    ----------
    folder : str or Path
        The ``--out`` folder of ``impep fit observer``.

    Returns
    -------
    record : dict
        The parsed ``fit.json``.
    files : tuple of str
        Names of the fit's files (relative to ``folder``), ``fit.json`` excluded.

    Raises
    ------
    DataError
        If ``folder`` is not a folder, has no readable ``fit.json`` (the fit did not finish,
        or this is not a fit folder), lists a path outside the folder or a missing file, or
        has no ``subjects.csv``.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError("--fit must be an `impep fit observer` output folder", path=str(folder))
    record_path = folder / "fit.json"
    if not record_path.is_file():
        raise DataError("not a finished `impep fit observer` folder (no fit.json; a fit "
                        "writes it last)", path=str(folder))
    try:
        record = json.loads(record_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"cannot read fit.json: {exc}", path=str(record_path)) from None
    if not isinstance(record, dict):
        raise DataError("fit.json must hold a JSON object", path=str(record_path))
    listed = record.get("files")
    if listed is None:
        subjects = record.get("subjects") or []
        names = [name for name, wrote in _LEGACY_FIT_FILES if wrote(record)]
        if subjects:
            names += [f"sub-{subjects[0]}_trace.png", f"sub-{subjects[0]}_corner.png"]
        files = tuple(n for n in names if (folder / n).is_file())
    else:
        if not isinstance(listed, list) or not all(isinstance(n, str) for n in listed):
            raise DataError(f"fit.json: files must be a list of file names, got {listed!r}",
                            path=str(record_path))
        files = []
        for name in listed:
            relative = Path(name)
            if relative.is_absolute() or ".." in relative.parts or not relative.parts:
                raise DataError(f"fit.json: files: {name!r} is not a name inside the fit "
                                "folder", path=str(record_path))
            if relative.as_posix() == "fit.json":
                continue
            if not (folder / relative).is_file():
                raise DataError(f"fit.json lists {name}, which is missing (the folder was "
                                "changed after the fit)", path=str(folder))
            files.append(relative.as_posix())
        files = tuple(files)
    if "subjects.csv" not in files:
        raise DataError("not an `impep fit observer` folder (no subjects.csv"
                        + (" in fit.json's files" if listed is not None else "") + ")",
                        path=str(folder))
    return record, files


def _fit_section(report: Report, folder: Path, record: dict, files: Sequence[str], F) -> None:
    """The report section of one observer fit, from the files that fit wrote only."""
    name = folder.name
    title = f"Observer fit: {record.get('observer', name)} ({folder})"
    section = report.section(title)
    section.text(
        f"Model {record.get('model', '?')} ({record.get('observer', '?')}), free parameters "
        f"{', '.join(record.get('free', [])) or '?'}; {record.get('n_walkers', '?')} walkers x "
        f"{record.get('n_steps', '?')} steps, seed {record.get('seed', '?')}, "
        f"{'hierarchical' if record.get('hierarchical') else 'per subject'}; "
        f"{len(record.get('warnings', []))} convergence warning(s).")
    subjects = pd.read_csv(folder / "subjects.csv")
    section.figure(f"fit-{name}_posteriors",
                   F.fig_observer_posteriors(subjects, title=record.get("observer", name)),
                   "Posterior mean and 90 % interval of every parameter per subject"
                   + (" (x: the simulated observer's true value)" if "true" in subjects
                      else "") + ".")
    if "covered" in subjects:
        covered = subjects["covered"].astype(bool)
        section.text(f"The 90 % intervals cover the simulated truth in {int(covered.sum())} "
                     f"of {len(covered)} subject-parameter pairs.")
    predictive = _read_optional_csv(folder / "posterior_predictive.csv", files)
    if predictive is None:
        section.text("No posterior predictive draws were made for this fit (--predictive 0).")
    else:
        section.figure(f"fit-{name}_predictive",
                       F.fig_posterior_predictive(predictive,
                                                  title=record.get("observer", name)),
                       "Observed percent A/B time per trial against the posterior predictive "
                       "mean (90 % interval as vertical lines).")
    for table_name, caption in (("population.csv", "Population posterior"),
                                ("recovery.csv", "Recovery of the simulating population")):
        if table_name in files:
            section.table(f"fit-{name}_{table_name[:-4]}", pd.read_csv(folder / table_name),
                          caption)
    for png in sorted(f for f in files if f.lower().endswith(".png")):
        stem = Path(png).stem
        section.figure(f"fit-{name}_{stem}", (folder / png).read_bytes(),
                       f"{Path(png).name} from the fit folder (impep fit observer).")


# ==================================================================== simulation report
def _read_tsv(path: Path) -> pd.DataFrame:
    if not path.is_file():
        raise DataError("missing run table", path=str(path))
    return pd.read_csv(path, sep="\t", na_values=["n/a"], keep_default_na=False)


def simulation_report(run: str | Path, out: str | Path, *, threshold: float = 0.7,
                      max_snapshots: int = 8) -> ReportFiles:
    """An active-perception run folder: map snapshots, gaze time line, stage timings.

    Parameters
    ----------
    run : str or Path
        The run folder (``run.json``, ``task-*_gaze.tsv``, ``*_fixations.tsv``,
        ``*_timings.tsv``, ``*_snapshots.tsv`` and ``snapshots/*.npz``).
    out : str or Path
        Output folder.
    threshold : float
        Occupancy above which cells are drawn (0.7, as Fig. 4.13's caption).
    max_snapshots : int
        At most this many gaze shifts are drawn.

    Raises
    ------
    DataError
        If ``out`` cannot be written (checked first), or ``run`` is not a run folder.
    """
    from impep.models.bvm import BVMConfig
    from impep.reports import figures as F

    out = check_output_folder(out)
    run = Path(run)
    record_path = run / "run.json"
    if not record_path.is_file():
        raise DataError("not an active-perception run folder (no run.json)", path=str(run))
    record = json.loads(record_path.read_text())
    protocol = record.get("protocol", {})
    grid = protocol.get("grid")
    if not grid:
        raise DataError("run.json has no protocol.grid", path=str(record_path))
    cfg = BVMConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in grid.items()})

    def table(suffix: str) -> pd.DataFrame:
        found = sorted(run.glob(f"task-*_{suffix}.tsv"))
        if not found:
            raise DataError(f"no task-*_{suffix}.tsv", path=str(run))
        return _read_tsv(found[0])

    gaze, fixations, timings = table("gaze"), table("fixations"), table("timings")
    summary = record.get("summary", {})
    report = Report(f"impep simulation report: {protocol.get('name', run.name)}",
                    meta=_base_meta("impep report simulation", run=str(run),
                                    scenario=record.get("scenario"), seed=record.get("seed"),
                                    protocol=protocol.get("name")))
    section = report.section("Run")
    if protocol.get("title"):
        section.text(str(protocol["title"]) + ". " + str(protocol.get("description", "")))
    if protocol.get("expected"):
        section.text(f"**Expected (thesis):** {protocol['expected']}")
    people = summary.get("first_fixation_s", {}) or {}
    fixated = ", ".join(f"{name} at {_f(t)} s" for name, t in people.items() if t is not None)
    missed = [name for name, t in people.items() if t is None]
    section.text(
        f"**This run:** {_f(summary.get('simulated_s', math.nan))} s of "
        f"{'simulated' if record.get('simulated') else 'real'} time in "
        f"{summary.get('steps', len(gaze))} BVM steps at {_f(summary.get('bvm_rate_hz'))} Hz "
        f"(map: {cfg.n_cells} cells, N = {cfg.n_distance}, "
        f"{_f(math.degrees(cfg.d_theta))} x {_f(math.degrees(cfg.d_phi))} deg); "
        f"{len(fixations)} fixations; "
        + (f"people fixated: {fixated}" if fixated else "no person fixated")
        + (f"; never fixated: {', '.join(missed)}" if missed else "")
        + f". Loop rate {_f(summary.get('loop_rate_hz'))} Hz of wall-clock time "
        f"({_f(summary.get('wall_s'))} s). Seed {record.get('seed')}.")
    if summary.get("device_gaps"):
        gaps = pd.DataFrame(summary["device_gaps"])
        section.table("device-gaps", gaps, "Devices that failed during the run")
    report.numbers["summary"] = summary

    snap_table = table("snapshots")
    snapshots = []
    for n, row in snap_table.iterrows():
        path = run / str(row["file"])
        if not path.is_file():
            raise DataError("missing map snapshot", path=str(path))
        with np.load(path) as npz:
            occupancy = np.asarray(npz["occupancy"])
            offset = tuple(int(v) for v in npz["map_offset"])
        fixation = fixations.iloc[n] if n < len(fixations) else None
        gaze_dir = None
        label = None
        if fixation is not None:
            gaze_dir = (math.radians(float(fixation["theta_deg"])),
                        math.radians(float(fixation["phi_deg"])))
            target = fixation.get("target")
            label = f"{fixation.get('dominant')}" + (
                f" -> {target}" if isinstance(target, str) and target else "")
        snapshots.append({"t": float(row["onset"]), "occupancy": occupancy,
                          "map_offset": offset, "gaze": gaze_dir, "label": label})
    section = report.section("The map at each gaze shift (Figs 4.13-4.16)")
    if snapshots:
        counts = [int(np.count_nonzero(s["occupancy"] > threshold)) for s in snapshots]
        section.figure("map-snapshots",
                       F.fig_map_snapshots(snapshots, cfg, threshold=threshold,
                                           max_panels=max_snapshots,
                                           title=protocol.get("name", "run")),
                       "Frontal (Z out of the page) and top views of the cells with P(O) > "
                       f"{threshold:g} at gaze shifts, in the neck frame, coloured by "
                       "distance; blue arrow: the commanded gaze.")
        section.text(f"{len(snapshots)} gaze shifts; cells above {threshold:g}: "
                     f"{min(counts)} to {max(counts)} (of {cfg.n_cells}, "
                     f"{_f(100 * max(counts) / cfg.n_cells)} % at most).")
    else:
        section.text("No gaze shift was commanded: no snapshot.")
    section = report.section("Gaze time line (Fig. 5.10)")
    section.figure("gaze-timeline",
                   F.fig_gaze_timeline(gaze, fixations,
                                       title=f"{protocol.get('name', 'run')}: gaze and the "
                                             "dominating behaviour"),
                   "Head azimuth over time with the gaze-shift commands; lanes: the hierarchy "
                   "level that dominated each decision (AE exploration, AS auditory saliency, "
                   "FD face, OF optical flow, IoR) and the person fixated.")
    if len(fixations):
        dominant = fixations["dominant"].astype(str).value_counts()
        section.text("Dominant behaviour at the decisions: "
                     + ", ".join(f"{k} x{v}" for k, v in dominant.items()) + ".")
        section.table("fixations", fixations, "Fixations")
    section = report.section("Stage timings")
    section.figure("stage-timings",
                   F.fig_stage_timings(timings, title=protocol.get("name", "run")),
                   "Wall-clock ms per loop step and stage (box: quartiles; whiskers: 1.5 IQR).")
    stage = summary.get("stage_ms") or {}
    if stage:
        frame = pd.DataFrame([{"stage": k, "mean_ms": v} for k, v in stage.items()])
        section.table("stage-means", frame, "Mean ms per step (run summary, all steps)")
    recordings = sorted(p.name for p in run.glob("*.rrd"))
    if recordings:
        report.intro.append("Rerun recording(s) in the run folder: " + ", ".join(recordings)
                            + " (open with `impep view`).")
    return write_report(report, out)
