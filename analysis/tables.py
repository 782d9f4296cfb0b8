"""The thesis's statistics tables for whichever ch. 3 experiments a dataset holds.

For each task in a loaded dataset (:func:`impep.analysis.load.load_dataset`) the analyses the thesis
reports (sec. 3.2.1-3.2.2), on per-subject cell means:

* aperture coherence (Exps 1-2) and the pre-run: main effect of grating angle on percent
  coherent time; on the most ambiguous angles (-45/-23 or -45/+23, and +-45; Exp. 2 pools them)
  the main effect of global motion direction and the within-subject contrasts right vs left,
  right vs up, left vs up (Exp. 2 also down, and horizontal vs vertical);
* plaid coherence (Exp. 3): main effect of direction and Bonferroni *post hoc* pairs;
* visual context on auditory direction (Fig. 3.4): the normalised index
  ``(%L - %R) / (%L + %R)`` by visual context (main effect, *post hoc*), with the auditory
  condition as a second factor, and the local-orientation control (Fig. 3.5; between subjects,
  since each subject sees their own most ambiguous orientation);
* auditory context on visual coherence (Fig. 3.6): percent coherent by auditory motion.

Unknown tasks get the main effect of every condition column with two or more levels.
Each table is an :class:`AnalysisTable` (a DataFrame with a title and the thesis's value for
comparison); :func:`write_tables` writes them as CSV and one Markdown file.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pingouin as pg

from impep.analysis.glm import posthoc_pairwise, rm_anova, within_contrast
from impep.analysis.metrics import add_direction_index, subject_means
from impep.models.errors import DataError

__all__ = ["AnalysisTable", "experiment_tables", "write_tables"]

SUBJECT = "participant_id"
AMBIGUOUS = ("-45/-23", "-45/+23", "-23/+45", "-45/+45")


@dataclass(frozen=True)
class AnalysisTable:
    """One table of results.

    Attributes
    ----------
    name : str
        File stem (``<task>_<analysis>``).
    task : str
    title : str
        What it shows.
    frame : DataFrame
    thesis : str
        What the thesis reports for the same analysis (empty when nothing comparable).
    """

    name: str
    task: str
    title: str
    frame: pd.DataFrame
    thesis: str = ""


def _kind(task: str, protocol: str | None, trials: pd.DataFrame) -> str:
    label = (protocol or task).lower().replace("-", "")
    if "visualonauditory" in label:
        return "visual-on-auditory"
    if "auditoryonvisual" in label:
        return "auditory-on-visual"
    if "plaid" in label or "exp3" in label:
        return "plaid"
    if "exp2" in label:
        return "exp2"
    if "exp1" in label:
        return "exp1"
    if "prerun" in label:
        return "prerun"
    if (trials["report"] == "audio_direction").all():
        return "visual-on-auditory"
    return "generic"


def _means_table(data: pd.DataFrame, dv: str, factors: Sequence[str], task: str, name: str,
                 title: str) -> AnalysisTable:
    per_subject = subject_means(data, dv, list(factors), SUBJECT)
    grouped = per_subject.groupby(list(factors), observed=True, sort=True)[dv]
    frame = pd.DataFrame({"mean": grouped.mean(), "sem": grouped.sem(),
                          "n_subjects": grouped.count()}).reset_index()
    return AnalysisTable(f"{task}_{name}", task, title, frame)


def _levels_present(data: pd.DataFrame, factor: str, levels: Sequence[str]) -> list[str]:
    have = set(data[factor].dropna().astype(str))
    return [level for level in levels if level in have]


def _contrasts(data: pd.DataFrame, dv: str, pairs, task: str, title: str,
               thesis: str) -> AnalysisTable | None:
    rows = []
    for a, b in pairs:
        needed = [*([a] if isinstance(a, str) else a), *([b] if isinstance(b, str) else b)]
        if not set(needed) <= set(data["visual_direction"].astype(str)):
            continue
        rows.append(within_contrast(data, dv, "visual_direction", a, b, SUBJECT))
    if not rows:
        return None
    return AnalysisTable(f"{task}_contrasts", task, title, pd.DataFrame(rows), thesis)


def _anova(data: pd.DataFrame, dv: str, within, task: str, name: str, title: str,
           thesis: str = "") -> AnalysisTable | None:
    try:
        frame = rm_anova(data, dv, within, SUBJECT)
    except DataError:
        return None
    return AnalysisTable(f"{task}_{name}", task, title, frame, thesis)


def _posthoc(data: pd.DataFrame, dv: str, factor: str, task: str, title: str,
             thesis: str = "") -> AnalysisTable | None:
    try:
        frame = posthoc_pairwise(data, dv, factor, SUBJECT)
    except DataError:
        return None
    return AnalysisTable(f"{task}_posthoc_{factor}", task, title, frame, thesis)


def _coherence_tables(data: pd.DataFrame, task: str, kind: str) -> list[AnalysisTable | None]:
    dv = "percent_a"
    out: list[AnalysisTable | None] = [
        _means_table(data, dv, ["orientation", "visual_direction"], task, "means",
                     "Percent coherent time by grating angle and direction (mean of subject "
                     "means, SEM)")]
    thesis_angle = {"exp1": "F = 47.250, P < .001 (Exp. 1, n = 11)",
                    "exp2": "F = 19.692, P << .001 (Exp. 2)"}.get(kind, "")
    out.append(_anova(data, dv, "orientation", task, "anova_orientation",
                      "Main effect of grating angle on percent coherent time", thesis_angle))
    ambiguous = data[data["orientation"].astype(str).isin(AMBIGUOUS)]
    if ambiguous.empty:
        ambiguous = data
    thesis_direction = {"exp1": "F = 11.7, P < .002 (ambiguous angles -45/23 and +-45)",
                        "exp2": "F = 6.179, P < .006 (ambiguous angles pooled)"}.get(kind, "")
    out.append(_anova(ambiguous, dv, "visual_direction", task, "anova_direction",
                      "Main effect of global motion direction (most ambiguous angles "
                      f"{', '.join(sorted(set(ambiguous['orientation'].astype(str))))})",
                      thesis_direction))
    pairs = [("right", "left"), ("right", "up"), ("left", "up"), ("right", "down"),
             ("left", "down"), (("left", "right"), ("up", "down"))]
    thesis_contrasts = {
        "exp1": "right vs left F = 5.537, P = .04; right vs up F = 14.293, P = .004; left vs "
                "up F = 9.975, P = .01",
        "exp2": "right vs left F = 9.275, P = .029; right vs up F = 22.237, P = .005; right vs "
                "down F = 11.179, P = .020; left vs up P = .205, left vs down P = .189; "
                "horizontal vs vertical P < 0.05"}.get(kind, "")
    out.append(_contrasts(ambiguous, dv, pairs, task,
                          "Within-subject contrasts of direction, F(1, n - 1)",
                          thesis_contrasts))
    return out


def experiment_tables(dataset) -> list[AnalysisTable]:
    """Every table the thesis reports for the experiments in ``dataset``.

    Parameters
    ----------
    dataset : analysis.load.Dataset

    Returns
    -------
    list of AnalysisTable
        In task order; analyses a dataset cannot support (too few subjects or levels) are
        left out.
    """
    tables: list[AnalysisTable | None] = []
    trials = dataset.trials
    if trials.empty:
        raise DataError(f"no trials in {dataset.root}")
    for task in dataset.tasks:
        data = trials[trials["task"] == task].copy()
        for column in ("orientation", "visual_direction", "audio_motion"):
            data[column] = data[column].astype("string").fillna("none").astype(str)
        kind = _kind(task, dataset.protocol_name(task), data)
        if kind in ("exp1", "exp2", "prerun"):
            tables += _coherence_tables(data, task, kind)
        elif kind == "plaid":
            tables.append(_means_table(data, "percent_a", ["visual_direction"], task, "means",
                                       "Percent coherent time by direction (plaids)"))
            tables.append(_anova(data, "percent_a", "visual_direction", task, "anova_direction",
                                 "Main effect of direction of motion (plaids)",
                                 "F = 22.4, p << 0.001, n = 15 (Exp. 3)"))
            tables.append(_posthoc(data, "percent_a", "visual_direction", task,
                                   "Bonferroni post hoc comparisons of directions",
                                   "up vs right p << 0.001; up vs left p = 0.001; down vs right "
                                   "p = 0.008; down vs left p = 0.001; left vs right n.s."))
        elif kind == "visual-on-auditory":
            data = add_direction_index(data)
            tables.append(_means_table(data, "direction_index", ["visual_direction",
                                                                 "audio_motion"], task, "means",
                                       "Normalised auditory direction index (%L - %R) / "
                                       "(%L + %R) by visual context (Fig. 3.4)"))
            tables.append(_anova(data, "direction_index", "visual_direction", task,
                                 "anova_visual_context",
                                 "Main effect of visual context on perceived auditory direction",
                                 "p << 0.0001 (12 subjects)"))
            tables.append(_anova(data, "direction_index", ["visual_direction", "audio_motion"],
                                 task, "anova_visual_by_audio",
                                 "Visual context x auditory condition"))
            tables.append(_posthoc(data, "direction_index", "visual_direction", task,
                                   "Post hoc comparisons of visual contexts (Bonferroni)",
                                   "rightward context p < 0.001, leftward p < 0.002"))
            tables.append(_orientation_control(data, task))
        elif kind == "auditory-on-visual":
            tables.append(_means_table(data, "percent_a", ["audio_motion", "visual_direction"],
                                       task, "means", "Percent coherent time by auditory "
                                       "context (Fig. 3.6)"))
            tables.append(_anova(data, "percent_a", "audio_motion", task,
                                 "anova_auditory_context",
                                 "Main effect of auditory context on visual coherence",
                                 "p = 0.5, n.s."))
            tables.append(_posthoc(data, "percent_a", "audio_motion", task,
                                   "Post hoc comparisons of auditory contexts (Bonferroni)",
                                   "no auditory contextual effect"))
        else:
            dv = "percent_a"
            for factor in ("orientation", "visual_direction", "audio_motion"):
                if data[factor].nunique() >= 2:
                    tables.append(_anova(data, dv, factor, task, f"anova_{factor}",
                                         f"Main effect of {factor} on percent A time"))
    return [t for t in tables if t is not None]


def _orientation_control(data: pd.DataFrame, task: str) -> AnalysisTable | None:
    per_subject = subject_means(data[data["visual_direction"] != "none"], "direction_index",
                                ["orientation"], SUBJECT)
    if per_subject["orientation"].nunique() < 2:
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if per_subject.groupby(SUBJECT)["orientation"].nunique().max() > 1:
            frame = rm_anova(data, "direction_index", "orientation", SUBJECT)
        else:  # each subject saw one (their most ambiguous) orientation: between subjects
            frame = pg.anova(data=per_subject, dv="direction_index", between="orientation",
                             detailed=False)
    return AnalysisTable(f"{task}_orientation_control", task,
                         "Local orientation control (Fig. 3.5): effect of grating orientation on "
                         "the direction index", frame, "no significant effect (Fig. 3.5)")


def _markdown(frame: pd.DataFrame) -> str:
    def cell(value) -> str:
        if isinstance(value, float | np.floating):
            return "" if np.isnan(value) else f"{value:.4g}"
        return str(value)

    header = "| " + " | ".join(map(str, frame.columns)) + " |"
    rule = "|" + "---|" * len(frame.columns)
    rows = ["| " + " | ".join(cell(v) for v in row) + " |"
            for row in frame.itertuples(index=False)]
    return "\n".join([header, rule, *rows])


def write_tables(tables: Sequence[AnalysisTable], out: str | Path, *,
                 title: str = "impep analyze") -> list[Path]:
    """Write each table as ``<name>.csv`` and all of them into ``analysis.md`` under ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    lines = [f"# {title}", ""]
    current = None
    for table in tables:
        path = out / f"{table.name}.csv"
        table.frame.to_csv(path, index=False)
        written.append(path)
        if table.task != current:
            lines += [f"## {table.task}", ""]
            current = table.task
        lines += [f"### {table.title}", "", _markdown(table.frame), ""]
        if table.thesis:
            lines += [f"Thesis: {table.thesis}", ""]
    markdown = out / "analysis.md"
    markdown.write_text("\n".join(lines), encoding="utf-8")
    written.append(markdown)
    return written
