"""The stages of ``impep demo``: the toolkit's main job, end to end, no hardware, no network.

1. **Simulated study**: 12 simulated participants (parameters drawn from a known population)
   run the visuo-auditory context experiment of sec. 3.2.2 (``context-visual-on-auditory``,
   pre-run included) through the same runner and BIDS writer as people (``impep run``).
2. **Analysis and fit**: the thesis's repeated-measures tables (``impep analyze``), then the
   audio-visual observer fitted back with emcee (``impep fit observer``): do the 90 % credible
   intervals cover the population that generated the data? A study report follows.
3. **Active perception**: the simulated IMPEP head in the ``two-speakers`` room with the full
   gaze hierarchy at the Fig. 5.7 baseline (``impep simulate``), with a rerun recording and a
   simulation report.
4. **Thesis figures**: the model figures of the thesis recomputed by the library
   (``impep report thesis``).

Every stage runs the very CLI command a user would type (:func:`impep.experiments.cli.main`), writes
under its own numbered folder of ``out``, and returns summary lines read back from the files it
wrote, so the summary printed at the end is what the outputs hold.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from impep.models.errors import ImpepError

__all__ = ["STAGES", "DemoStage", "run_demo"]

#: Seed of the whole demo (the study's population draws, the samplers, the simulation).
DEMO_SEED = 2010


def _cli(*argv: str) -> None:
    from impep.experiments.cli import main

    status = main(list(argv))
    if status != 0:
        raise ImpepError(f"`impep {' '.join(argv)}` exited with status {status}")


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


@dataclass(frozen=True)
class DemoStage:
    """One stage: a title, its folder name and the function that runs it.

    ``run(folder, quick, context)`` writes under ``folder``, may leave results in ``context``
    for later stages, and returns summary lines.
    """

    title: str
    folder: str
    run: Callable[[Path, bool, dict], list[str]]


def _installation(folder: Path, quick: bool, context: dict) -> list[str]:
    from impep.experiments.commands.doctor import run_checks

    checks = run_checks()
    lines = [f"{'OK' if c.ok else '--'}  {c.name}: {c.detail}" for c in checks]
    (folder / "doctor.txt").write_text("\n".join(lines) + "\n")
    required = [c for c in checks if c.required]
    missing = [c.name for c in required if not c.ok]
    if missing:
        raise ImpepError(f"required packages missing or broken: {', '.join(missing)} "
                         "(see doctor.txt)")
    backends = sum(c.ok for c in checks if not c.required)
    return [f"installation: all {len(required)} required packages OK; {backends} device back "
            f"ends load here (doctor.txt)"]


#: The demo study's protocol (its pre-run is run first for each participant).
STUDY_PROTOCOL = "context-visual-on-auditory"


def _finished_sessions(data: Path) -> list[str]:
    """Labels of the participants whose demo-study session is finished (journal record)."""
    from impep.experiments.data import DatasetWriter, SessionRecorder
    from impep.experiments.protocol import load_protocol

    if not (data / "participants.tsv").is_file():
        return []
    dataset, task = DatasetWriter(data), load_protocol(STUDY_PROTOCOL).task
    labels = [row["participant_id"][4:] for row in dataset.participants()]
    return [label for label in labels
            if SessionRecorder(dataset, label, "1", task).read_state().finished]


def _study(folder: Path, quick: bool, context: dict) -> list[str]:
    """Stage 1. A second ``make demo`` reuses the finished sessions (``--resume`` reports
    them and leaves them alone, with the same seed: the same simulated subjects) and runs only
    what is missing; a study begun with other settings is refused, never mixed."""
    data = folder / "data"
    n = 6 if quick else 12
    reused = _finished_sessions(data)
    _cli("run", STUDY_PROTOCOL, "--backend", "simulated", "--participants",
         str(n), "--seed", str(DEMO_SEED), "--data", str(data), "--no-progress", "--resume")
    context["dataset"] = data
    with open(data / "participants.tsv", encoding="utf-8") as handle:
        participants = sum(1 for _ in handle) - 1
    again = (f"; {len(reused)} finished session(s) of an earlier demo reused"
             if reused else "")
    return [f"study: {participants} simulated participants ran the pre-run and "
            f"{STUDY_PROTOCOL} (BIDS dataset: {data}){again}"]


def _analysis(folder: Path, quick: bool, context: dict) -> list[str]:
    data = context["dataset"]
    tables = folder / "tables"
    _cli("analyze", str(data), "--out", str(tables))
    lines = []
    means = _read_csv(tables / "contextvisualonauditory_means.csv")
    index = {}
    for row in means:
        index.setdefault(row["visual_direction"], []).append(float(row["mean"]))
    shown = ", ".join(f"{v} {sum(x) / len(x):+.2f}" for v, x in sorted(index.items()))
    anova = _read_csv(tables / "contextvisualonauditory_anova_visual_context.csv")[0]
    lines.append(
        f"effect found: visual context shifts the auditory direction index (Fig. 3.4: {shown});"
        f" F({anova['ddof1']}, {anova['ddof2']}) = {float(anova['F']):.1f}, "
        f"p = {float(anova['p_unc']):.1e} (thesis: p << 0.0001)")

    fit_dir = folder / "fit"
    steps = "150" if quick else "300"
    _cli("fit", "observer", str(data), "--model", "audiovisual", "--out", str(fit_dir),
         "--seed", str(DEMO_SEED), "--steps", steps)
    record = json.loads((fit_dir / "fit.json").read_text())
    covered = record.get("population_covered")
    if covered:
        lines.append(
            f"parameters recovered: the 90 % intervals of the population means cover "
            f"{covered['mu']} of {covered['of']} true values, of the SDs "
            f"{covered['sigma']} of {covered['of']} (fit: {fit_dir})")
    subjects = record.get("subject_intervals_covering_truth")
    if subjects:
        lines.append(f"per-subject 90 % intervals cover the true value in {subjects['covered']}"
                     f" of {subjects['of']} cases")
    report = folder / "study-report"
    _cli("report", "study", str(data), "--fit", str(fit_dir), "--out", str(report))
    lines.append(f"study report: {report / 'report.html'}")
    return lines


def _simulation(folder: Path, quick: bool, context: dict) -> list[str]:
    run = folder / "run"
    recording = folder / "two-speakers.rrd"
    seconds = "8" if quick else "12"
    _cli("simulate", "two-speakers", "--seconds", seconds, "--seed", str(DEMO_SEED),
         "--out", str(run), "--rerun", str(recording), "--overwrite")
    summary = json.loads((run / "run.json").read_text())["summary"]
    people = summary["first_fixation_s"]
    seen = ", ".join(f"{name} at {t:.2f} s" if t is not None else f"{name} never"
                     for name, t in people.items())
    report = folder / "simulation-report"
    _cli("report", "simulation", str(run), "--out", str(report))
    return [
        f"speakers fixated: {len(summary['people_fixated'])} of {len(people)} ({seen}) in "
        f"{summary['simulated_s']:g} simulated s, {summary['fixations']} gaze shifts",
        f"loop rate: {summary['loop_rate_hz']:.1f} BVM steps per wall second on this machine, "
        f"rendering the room, compilation and logging included (thesis: about 5 Hz on its "
        f"GPU); perceive {summary['stage_ms']['total']:.0f} ms/step (`impep bench loop`: the "
        f"loop alone)",
        f"rerun recording: {recording} (open with `impep view {recording}`); "
        f"simulation report: {report / 'report.html'}",
    ]


def _thesis(folder: Path, quick: bool, context: dict) -> list[str]:
    _cli("report", "thesis", "--out", str(folder), "--seed", str(DEMO_SEED),
         *(["--quick"] if quick else []))
    figures = sorted(p.name for p in (folder / "figures").glob("fig-*.png"))
    numbers = json.loads((folder / "report.json").read_text())["numbers"]
    los = numbers["fig_2_15"][0]
    binaural = numbers["fig_2_17"]
    inertial = numbers["fig_2_18"]
    return [
        f"thesis figures: {len(figures)} model figures recomputed; line of sight P(O) "
        f"{los['at_reading']:.2f} at the reading (Fig. 2.15), {1 - binaural['fraction_front']:.0%}"
        f" of localised cells behind the head (front-back confusion, Fig. 2.17), vestibular "
        f"pitch RMS {inertial['rms_pitch_deg']:.2f} deg vs {inertial['rms_pitch_gyro_deg']:.2f} "
        f"deg by gyro integration (Fig. 2.18): {folder / 'report.html'}"]


STAGES: list[DemoStage] = [
    DemoStage("installation check", "00-installation", _installation),
    DemoStage("simulated study (12 participants)", "01-study", _study),
    DemoStage("analysis and observer fit", "02-analysis", _analysis),
    DemoStage("active perception on the simulated head", "03-active-perception", _simulation),
    DemoStage("thesis figures", "04-thesis-report", _thesis),
]


def run_demo(out: Path, *, quick: bool = False) -> int:
    """Run every demo stage, writing under ``out``; return the exit status (0 when all ran)."""
    from impep.experiments.commands._console import console as make_console

    console = make_console()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    context: dict = {}
    summary: list[str] = []
    timings: list[str] = []
    started = time.perf_counter()
    for number, stage in enumerate(STAGES):
        console.rule(f"[bold]{number}/{len(STAGES) - 1} {stage.title}")
        begin = time.perf_counter()
        folder = out / stage.folder
        folder.mkdir(parents=True, exist_ok=True)
        summary.extend(stage.run(folder, quick, context))
        took = time.perf_counter() - begin
        timings.append(f"{stage.title}: {took:.0f} s -> {folder}")
        console.print(f"[green]done[/green] in {took:.0f} s -> {folder}")
    total = time.perf_counter() - started
    text = ["impep demo summary" + (" (quick)" if quick else ""), *summary, "",
            f"outputs (total {total / 60:.1f} min):", *timings]
    (out / "summary.txt").write_text("\n".join(text) + "\n")
    console.rule("[bold]summary")
    for line in summary:
        console.print(line, highlight=False, soft_wrap=True)
    console.print("")
    for line in timings:
        console.print(line, highlight=False, soft_wrap=True)
    console.print(f"all outputs under {out.resolve()} (summary.txt); total "
                  f"{math.ceil(total / 60)} min")
    return 0
