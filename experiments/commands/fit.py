"""``impep fit observer|hierarchy``: MCMC fits of models to people.

``impep fit observer DATASET --model bistable|audiovisual --out DIR``
    Fits a ch. 3 observer (:mod:`impep.models.observers`) to every participant's response time lines
    in a BIDS dataset with emcee (:func:`impep.analysis.fit.fit_observer`): per subject, then the
    population (mean and SD on the unconstrained scale, two-stage hierarchical model). The
    per-subject fits run in parallel on a dask ``LocalCluster`` (``--scheduler ADDRESS`` to
    use a running cluster, ``--scheduler serial`` for none; the results do not depend on it).
    When the participants are simulated observers of the same model, their true parameters
    (``participants.tsv``) and the default population are compared with the fit (recovery).
    Free parameters the design cannot inform (auditory ones without audio_direction trials,
    slopes with one grating orientation, a direction bias without both directions, ...) are
    refused before fitting, with the list of those the data do inform (``--params``); a
    parameter in which a subject's log-likelihood is flat across its prior's 5-95 % range is
    reported as a warning (and under ``flat_likelihood`` in ``fit.json``).

``impep fit hierarchy SOURCE --out DIR``
    Fits the Beta parameters of the gaze hierarchy (ch. 5, eq. 5.5) to fixation sequences
    (:func:`impep.analysis.gaze.fit_hierarchy`). SOURCE is a free-viewing BIDS dataset written by
    ``impep run free-viewing-vr --participant P ...`` -- every room presentation is re-rendered
    along the subject's own head trajectory, run through ``impep.models.perception.perceive`` and
    its
    fixations mapped to cells (:func:`impep.analysis.gaze.dataset_sequences`; the sequences are
    saved
    as ``OUT/sequences.npz`` for refits) -- or a gaze-sequence ``.npz`` file
    (:func:`impep.analysis.gaze.save_sequences`). ``--simulate PRESET`` first writes SOURCE with
    fixations drawn from a Fig. 5.7 / sec. 5.4 preset on random maps, a check that the fit
    recovers known parameters; SOURCE must then be a file (``.npz`` is appended when missing), and
    an existing one is replaced only with ``--force`` (as is ``OUT/sequences.npz`` of an earlier
    replay). ``--compare`` also fits pi_A, pi_B, pi_C and the switching model and ranks them by
    PSIS-LOO.

Both show a progress bar, print a summary table (means, 90 % intervals, R-hat, ESS,
autocorrelation time) and write CSV tables, ``fit.json`` (settings, seeds, warnings), a trace
plot and a corner plot under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import warnings
from pathlib import Path

from impep import environment
from impep.experiments.commands._types import positive_int, seed
from impep.models.observers import OBSERVER_KINDS, observer_kind

__all__ = ["register"]


def _progress_bar(console):
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
    )

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), console=console, transient=False)


def _print_table(console, frame, title: str, columns=None) -> None:
    """Print ``frame`` as a rich table. Every cell, header and the title are escaped: rich
    would read ``[exploration]`` in ``alpha[exploration]`` as a markup tag and drop it."""
    from rich.markup import escape

    from impep.experiments.commands._console import table as make_table

    frame = frame if columns is None else frame[[c for c in columns if c in frame.columns]]
    table = make_table(*(escape(str(c)) for c in frame.columns), title=escape(title),
                       title_justify="left")
    for row in frame.itertuples(index=False):
        table.add_row(*(escape(f"{v:.4g}" if isinstance(v, float) else str(v)) for v in row))
    console.print(table)


def _trace_and_corner(posterior, names, out: Path, stem: str, title: str) -> list[Path]:
    """Trace plot (every walker) and corner plot (pairwise scatter + histograms), by hand with
    matplotlib so that they work for any parameter count."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = list(names)[:8]
    index = [posterior.names.index(n) for n in names]
    samples = posterior.samples[:, :, index]
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 1.6 * len(names) + 0.6), sharex=True,
                             squeeze=False)
    for j, name in enumerate(names):
        ax = axes[j, 0]
        ax.plot(samples[:, :, j].T, color="k", alpha=0.15, lw=0.6)
        ax.set_ylabel(name, fontsize=8)
    axes[-1, 0].set_xlabel(f"step after burn-in ({posterior.burn} discarded)")
    fig.suptitle(f"{title}: trace of {samples.shape[0]} walkers")
    fig.tight_layout()
    trace = out / f"{stem}_trace.png"
    fig.savefig(trace, dpi=110)
    plt.close(fig)
    flat = samples.reshape(-1, len(names))
    n = len(names)
    fig, axes = plt.subplots(n, n, figsize=(1.9 * n + 0.8, 1.9 * n + 0.8), squeeze=False)
    for r in range(n):
        for c in range(n):
            ax = axes[r, c]
            if c > r:
                ax.axis("off")
                continue
            if r == c:
                ax.hist(flat[:, c], bins=40, color="0.3", histtype="stepfilled")
                lo, hi = np.quantile(flat[:, c], [0.05, 0.95])
                for v in (lo, hi):
                    ax.axvline(v, color="C3", lw=0.8, ls="--")
                ax.set_yticks([])
            else:
                ax.plot(flat[:, c], flat[:, r], ",", color="k", alpha=0.3)
            if r == n - 1:
                ax.set_xlabel(names[c], fontsize=7)
            else:
                ax.set_xticklabels([])
            if c == 0 and r > 0:
                ax.set_ylabel(names[r], fontsize=7)
            elif c > 0:
                ax.set_yticklabels([])
            ax.tick_params(labelsize=6)
    fig.suptitle(f"{title}: posterior (dashed: 90 % interval)")
    fig.tight_layout()
    corner = out / f"{stem}_corner.png"
    fig.savefig(corner, dpi=110)
    plt.close(fig)
    return [trace, corner]


def _observer(args: argparse.Namespace) -> int:
    from rich.markup import escape

    from impep.analysis.fit import (
        DEFAULT_FREE,
        OBSERVERS,
        default_priors,
        fit_observer,
        recovery_population,
        recovery_report,
    )
    from impep.analysis.load import load_dataset, observer_data
    from impep.experiments.commands._console import console as make_console
    from impep.models.errors import ConfigError

    console = make_console()
    cls = OBSERVERS[args.model]
    dataset = load_dataset(args.dataset)
    truth = dataset.observer_parameters()  # checked at load time: nothing fails after the fit
    subjects = observer_data(dataset, cls, tasks=args.task)
    names = (tuple(n.strip() for n in args.params.split(",") if n.strip()) if args.params
             else DEFAULT_FREE[cls.__name__])
    priors = default_priors(cls, names)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "fit.json").unlink(missing_ok=True)  # written last: an unfinished refit has none
    console.print(f"[bold]impep fit observer[/bold] {cls.__name__} on {len(subjects)} "
                  f"participants ({sum(len(s.trials) for s in subjects)} trials); free: "
                  f"{', '.join(names)}; seed {args.seed}")
    with _progress_bar(console) as progress:
        tasks = {"subjects": progress.add_task("subjects", total=len(subjects)),
                 "population": progress.add_task("population", total=args.population_steps,
                                                 visible=not args.no_hierarchical)}

        def report(stage, done, total):
            progress.update(tasks[stage], completed=done, total=total)

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fit = fit_observer(cls, subjects, priors, n_walkers=args.walkers,
                               n_steps=args.steps, seed=args.seed,
                               hierarchical=not args.no_hierarchical,
                               scheduler=args.scheduler, n_workers=args.workers,
                               population_steps=args.population_steps,
                               n_predictive=args.predictive, progress=report)
    subject_table = fit.subject_table()
    subject_table.to_csv(out / "subjects.csv", index=False)
    files = [out / "subjects.csv"]
    if not fit.posterior_predictive.empty:  # --predictive 0: no draws, no table
        fit.posterior_predictive.to_csv(out / "posterior_predictive.csv", index=False)
        files.append(out / "posterior_predictive.csv")
    record = {"command": "fit observer", "environment": environment(),
              "dataset": str(dataset.root), "model": args.model,
              "observer": cls.__name__, "free": list(names), "seed": args.seed,
              "n_walkers": args.walkers, "n_steps": args.steps, "scheduler": fit.scheduler,
              "hierarchical": not args.no_hierarchical, "warnings": fit.warnings,
              "flat_likelihood": {name: list(who) for name, who in fit.flat.items()},
              "subjects": list(fit.subjects)}
    kind = observer_kind(args.model).name
    simulated = (not dataset.participants.empty and "observer" in dataset.participants
                 and (dataset.participants["observer"] == kind).all())
    report = None
    if fit.population is not None:
        population = fit.population_table()
        population.to_csv(out / "population.csv", index=False)
        files.append(out / "population.csv")
        _print_table(console, population, "population (unconstrained scale; 90 % intervals)",
                     ["parameter", "scale", "mu_mean", "mu_lower", "mu_upper", "sigma_mean",
                      "sigma_lower", "sigma_upper", "median_natural", "r_hat_mu", "tau_mu"])
        if simulated:
            truth_population = recovery_population(cls, names)
            recovery = fit.recovery(truth_population)
            recovery.to_csv(out / "recovery.csv", index=False)
            files.append(out / "recovery.csv")
            _print_table(console, recovery, "recovery of the simulating population",
                         ["parameter", "true_mu", "mu_lower", "mu_upper", "mu_covered",
                          "true_sigma", "sigma_lower", "sigma_upper", "sigma_covered"])
            record["population_covered"] = {
                "mu": int(recovery["mu_covered"].sum()),
                "sigma": int(recovery["sigma_covered"].sum()), "of": len(recovery)}
            if truth and all(f"sub-{s}" in truth for s in fit.subjects):
                report = recovery_report(fit, truth, truth_population)
                (out / "recovery.json").write_text(json.dumps(report.to_json(), indent=2,
                                                              default=str) + "\n")
                files.append(out / "recovery.json")
                record["recovery"] = report.to_json()["totals"]
                record["recovery_honest"] = report.honest
        files += _trace_and_corner(fit.population, fit.population.names[:len(names)], out,
                                   "population", "population means mu")
    if simulated and truth:
        rows = subject_table.copy()
        rows["true"] = [truth.get(f"sub-{s}", {}).get(p, math.nan)
                        for s, p in zip(rows["subject"], rows["parameter"], strict=True)]
        rows["covered"] = (rows["lower"] <= rows["true"]) & (rows["true"] <= rows["upper"])
        rows.to_csv(out / "subjects.csv", index=False)
        record["subject_intervals_covering_truth"] = {"covered": int(rows["covered"].sum()),
                                                      "of": len(rows)}
        subject_table = rows
    _print_table(console, subject_table, "subjects (90 % intervals"
                 + (", under the population" if fit.population is not None else "") + ")",
                 ["subject", "parameter", "mean", "lower", "upper", "true", "covered",
                  "r_hat", "ess_bulk", "tau"])
    first = fit.subjects[0]
    files += _trace_and_corner(fit.per_subject[first], fit.names, out, f"sub-{first}",
                               f"sub-{first}")
    record["files"] = [f.relative_to(out).as_posix() for f in files]  # what this fit wrote
    (out / "fit.json").write_text(json.dumps(record, indent=2, default=str) + "\n")
    files.append(out / "fit.json")
    shown = len(fit.flat) + 5  # every flat-likelihood warning (they come first), 5 others
    for message in fit.warnings[:shown]:
        console.print(f"[yellow]warning:[/yellow] {escape(message)}")
    if len(fit.warnings) > shown:
        console.print(f"[yellow]... {len(fit.warnings) - shown} more warnings in "
                      "fit.json[/yellow]")
    if report is not None:
        console.print("[bold]recovery[/bold] " + "\n".join(report.lines()))
    console.print(f"wrote {len(files)} files under {out}")
    if not subjects:
        raise ConfigError("no subjects were fitted")
    return 0


def _hierarchy(args: argparse.Namespace) -> int:
    from impep.analysis.compare import MODELS, fit_models, information_criteria
    from impep.analysis.gaze import (
        fit_hierarchy,
        levels_at_cap,
        load_sequences,
        random_maps,
        save_sequences,
        sequence_path,
        simulate_gaze_sequence,
    )
    from impep.experiments.commands._console import console as make_console
    from impep.models.bvm import BVMConfig
    from impep.models.errors import ConfigError, DataError
    from impep.models.hierarchy import PRESETS, HierarchyParams

    console = make_console()
    out = Path(args.out)
    source = Path(args.source) if args.source else out / "sequences.npz"
    if args.simulate:
        if args.simulate not in PRESETS:
            raise ConfigError(f"--simulate must be one of {list(PRESETS)}, got {args.simulate}")
        if source.is_dir():
            raise ConfigError(f"--simulate writes SOURCE as a .npz file, but {source} is a "
                              "folder (a dataset?): name a file, or leave SOURCE out to write "
                              "OUT/sequences.npz")
        if sequence_path(source).exists() and not args.force:
            raise DataError("exists: --simulate refuses to overwrite it (pass --force to "
                            "replace it, or name another SOURCE)",
                            path=str(sequence_path(source)))
    elif source.is_dir() and (out / "sequences.npz").exists() and not args.force:
        raise DataError(f"exists: the sequences of an earlier replay. Fit them without "
                        f"replaying again (impep fit hierarchy {out / 'sequences.npz'} --out "
                        f"{out}), or pass --force to replay and replace them",
                        path=str(out / "sequences.npz"))
    out.mkdir(parents=True, exist_ok=True)
    (out / "fit.json").unlink(missing_ok=True)  # written last: an unfinished refit has none
    if args.simulate:
        cfg = BVMConfig(n_distance=2, rho_min=0.5, rho_max=5.0, d_theta_deg=30.0,
                        d_phi_deg=30.0)
        params = HierarchyParams.preset(args.simulate)
        sequences = []
        for n in range(args.subjects):
            U, Q = random_maps(cfg, args.fixations, [args.seed, n])
            sequences.append(simulate_gaze_sequence(params, cfg, U, Q, [args.seed, n, 1],
                                                    subject=f"{n + 1:02d}", trial="1"))
        source = save_sequences(source, sequences, overwrite=args.force,
                                preset=args.simulate, seed=args.seed, grid=list(cfg.shape))
        console.print(f"simulated {args.subjects} x {args.fixations} fixations from preset "
                      f"{args.simulate!r} into {source}")
    elif source.is_dir():
        source = _replay_dataset(console, args, source, out)
    sequences, metadata = load_sequences(source)
    levels = tuple(args.levels.split(",")) if args.levels else None
    console.print(f"[bold]impep fit hierarchy[/bold] {len(sequences)} sequences, "
                  f"{sum(s.n_fixations for s in sequences)} fixations; model {args.model}; "
                  f"seed {args.seed}")
    with _progress_bar(console) as progress:
        task = progress.add_task("fit", total=1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fit = fit_hierarchy(sequences, levels, model=args.model, n_walkers=args.walkers,
                                n_steps=args.steps, seed=args.seed, by_subject=args.by_subject,
                                scheduler=args.scheduler, n_workers=args.workers,
                                progress=lambda done, total: progress.update(
                                    task, completed=done, total=total))
    summary = fit.summary()
    truth = metadata.get("preset")
    if truth is not None:
        true = HierarchyParams.preset(truth)
        values = {f"{p}[{n}]": float(getattr(true.level(n), p)) for n in fit.levels
                  for p in ("alpha", "beta")}
        summary["true"] = summary["parameter"].map(values)
        summary["covered"] = (summary["q5"] <= summary["true"]) & (
            summary["true"] <= summary["q95"])
    summary.to_csv(out / "hierarchy.csv", index=False)
    _print_table(console, summary, "hierarchy parameters (90 % intervals)",
                 ["group", "parameter", "mean", "q5", "q95", "true", "covered", "r_hat",
                  "ess_bulk", "tau"])
    files = [out / "hierarchy.csv"]
    group = next(iter(fit.posteriors))
    files += _trace_and_corner(fit.posteriors[group], fit.posteriors[group].names, out,
                               "hierarchy", f"hierarchy ({group})")
    caps = {group: levels_at_cap(fit, [s for s in sequences if group == "all"
                                       or (s.subject or "all") == group], group)
            for group in fit.posteriors}
    at_cap = sorted({name for by_level in caps.values() for name, v in by_level.items()
                     if v["at_cap"]})
    record = {"command": "fit hierarchy", "environment": environment(),
              "source": str(source), "model": args.model,
              "levels": list(fit.levels), "seed": args.seed, "n_steps": args.steps,
              "scheduler": fit.scheduler, "metadata": metadata, "warnings": fit.warnings,
              "levels_at_cap": at_cap, "level_caps": caps}
    if args.compare:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fits = fit_models(sequences, MODELS, n_steps=args.steps, seed=args.seed,
                              n_walkers=args.walkers)
        table = information_criteria(fits).reset_index()
        table.to_csv(out / "model_comparison.csv", index=False)
        files.append(out / "model_comparison.csv")
        _print_table(console, table, "model comparison (PSIS-LOO, natural log)")
        record["best_model"] = str(table.iloc[0]["model"])
    (out / "fit.json").write_text(json.dumps(record, indent=2, default=str) + "\n")
    files.append(out / "fit.json")
    for message in fit.warnings[:5]:
        console.print(f"[yellow]warning:[/yellow] {message}")
    for name in at_cap:
        group, info = next((g, v[name]) for g, v in caps.items() if v.get(name, {}).get("at_cap"))
        console.print(f"[yellow]level at its cap:[/yellow] {name} ({group}): "
                      f"{info['share']:.0%} of the fixated cells sit at its clip "
                      f"{info['clip']:g}, where its pull is capped at {info['cap_nats']:.2f} "
                      f"nats; its fitted parameters are bounded by the clip, not by the data "
                      f"(HierarchyParams.clip)")
    console.print(f"wrote {len(files)} files under {out}")
    return 0


def _replay_dataset(console, args: argparse.Namespace, root: Path, out: Path) -> Path:
    """Replay a free-viewing BIDS dataset into ``OUT/sequences.npz`` (its path)."""
    from impep.analysis.gaze import ReplayOptions, dataset_sequences, save_sequences
    from impep.analysis.load import load_dataset
    from impep.models.bvm import BVMConfig
    from impep.models.errors import DataError

    try:
        dataset = load_dataset(root)
    except DataError as exc:
        raise DataError(f"{root} is not a BIDS dataset whose free-viewing runs can be replayed "
                        f"({exc})") from None
    calibration = None
    if args.calibration:
        from impep.models.sensors.audition import BinauralCalibration

        calibration = BinauralCalibration.load(args.calibration)
    options = ReplayOptions(
        bvm=BVMConfig(n_distance=args.n_distance, rho_min=args.rho_min, rho_max=args.rho_max,
                      d_theta_deg=args.d_theta_deg, d_phi_deg=args.d_phi_deg),
        render_width_px=args.render_width, step_s=args.step, calibration=calibration,
        seed=args.seed)
    info: list[dict] = []
    console.print(f"replaying the free-viewing runs of {root} through models.perception "
                  f"(map {options.bvm.shape}, {options.render_width_px} px frames, "
                  f"{1 / options.step_s:g} Hz steps, audition "
                  f"{'on' if calibration is not None else 'off (no --calibration)'})")
    with _progress_bar(console) as progress:
        task = progress.add_task("replay", total=None)
        sequences = dataset_sequences(dataset, options, info=info,
                                      progress=lambda done, total: progress.update(
                                          task, completed=done, total=total))
    import pandas as pd

    _print_table(console, pd.DataFrame(info), "replayed runs (fixations used / left out)")
    return save_sequences(out / "sequences.npz", sequences, overwrite=args.force,
                          dataset=str(root), replay=options.describe(), runs=info,
                          grid=list(options.bvm.shape))


def register(subparsers) -> None:
    """Add ``impep fit observer`` and ``impep fit hierarchy``."""
    parser = subparsers.add_parser(
        "fit", help="MCMC fits of observers and of the gaze hierarchy",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    kinds = parser.add_subparsers(dest="what", metavar="observer|hierarchy", required=True)
    observer = kinds.add_parser("observer", help="fit a ch. 3 observer to a BIDS dataset")
    observer.add_argument("dataset", metavar="DATASET", help="BIDS dataset root")
    observer.add_argument("--model", choices=[name for kind in OBSERVER_KINDS.values()
                                              for name in (kind.name, *kind.aliases)],
                          required=True, help="the observer: a canonical name or its alias")
    observer.add_argument("--out", metavar="DIR", required=True)
    observer.add_argument("--params", metavar="A,B,...",
                          help="parameters to fit (default: the observer's usual free set); "
                               "ones the data cannot inform are refused, naming those they do")
    observer.add_argument("--task", action="append", metavar="TASK",
                          help="only these task labels (repeatable)")
    observer.add_argument("--walkers", type=positive_int, default=16)
    observer.add_argument("--steps", type=positive_int, default=600)
    observer.add_argument("--population-steps", type=positive_int, default=1500)
    observer.add_argument("--predictive", type=int, default=10,
                          help="posterior draws simulated per subject (0: none)")
    observer.add_argument("--no-hierarchical", action="store_true",
                          help="per-subject fits only")
    observer.add_argument("--seed", type=seed, default=0)
    observer.add_argument("--scheduler", default="local",
                          help="'local' (dask LocalCluster, default), 'serial', or a dask "
                               "scheduler address such as tcp://host:8786")
    observer.add_argument("--workers", type=positive_int, default=None,
                          help="workers of the local cluster (default: one per CPU)")
    observer.set_defaults(func=_observer)
    hierarchy = kinds.add_parser("hierarchy", help="fit the gaze hierarchy to fixations")
    hierarchy.add_argument("source", metavar="SOURCE", nargs="?",
                           help="free-viewing BIDS dataset, or gaze-sequence .npz file "
                                "(default OUT/sequences.npz with --simulate)")
    hierarchy.add_argument("--out", metavar="DIR", required=True)
    hierarchy.add_argument("--simulate", metavar="PRESET",
                           help="first simulate fixations from a preset (baseline, swapped, ...)")
    hierarchy.add_argument("--force", action="store_true",
                           help="replace an existing sequence file (--simulate's SOURCE, or "
                                "OUT/sequences.npz of a replay)")
    hierarchy.add_argument("--subjects", type=positive_int, default=1)
    hierarchy.add_argument("--fixations", type=positive_int, default=300)
    hierarchy.add_argument("--levels", metavar="A,B,...", help="levels to fit (default all)")
    hierarchy.add_argument("--model", choices=("weighting", "switching"), default="weighting")
    hierarchy.add_argument("--compare", action="store_true",
                           help="also rank pi_A, pi_B, pi_C and switching by PSIS-LOO")
    hierarchy.add_argument("--by-subject", action="store_true")
    hierarchy.add_argument("--walkers", type=positive_int, default=None)
    hierarchy.add_argument("--steps", type=positive_int, default=800)
    hierarchy.add_argument("--seed", type=seed, default=0)
    hierarchy.add_argument("--scheduler", default="serial",
                           help="'serial' (default), 'local' or a dask scheduler address")
    hierarchy.add_argument("--workers", type=positive_int, default=None)
    replay = hierarchy.add_argument_group(
        "replay of a free-viewing dataset (analysis.gaze.ReplayOptions)")
    replay.add_argument("--n-distance", type=positive_int, default=8, help="distance shells")
    replay.add_argument("--rho-min", type=float, default=0.5, help="map near edge, m")
    replay.add_argument("--rho-max", type=float, default=8.0, help="map far edge, m")
    replay.add_argument("--d-theta-deg", type=float, default=5.0, help="azimuth cell, deg")
    replay.add_argument("--d-phi-deg", type=float, default=5.0, help="elevation cell, deg")
    replay.add_argument("--render-width", type=positive_int, default=160,
                        help="width of the re-rendered stereo frames, px")
    replay.add_argument("--step", type=float, default=0.05, help="BVM time step, s")
    replay.add_argument("--calibration", metavar="FILE",
                        help="binaural calibration (impep calibrate binaural): audition on")
    hierarchy.set_defaults(func=_hierarchy)
