"""The ``impep bench`` harness: every kernel timed beside a naive or peer implementation.

Each module in :mod:`impep.reports.benchmarks` (one per subsystem: ``bvm``, ``sensors``,
``frontends``, ...) defines ``cases(quick: bool) -> list[BenchCase]``. The harness warms each case
up (compile time reported separately), times repeated runs, and reports the median and the
interquartile range of our implementation and of its reference in the same process, their
ratio (``reference / ours``: above 1 means ours is faster), any extra metrics a case computes
(accuracy, bandwidth bounds), and the machine it ran on, as a rich table, JSON and Markdown.

Examples
--------
>>> case = BenchCase("sum", "demo", run=lambda: sum(range(100)),
...                  reference=lambda: sum(list(range(100))), reference_label="list")
>>> result = run_case(case, repeats=3, min_time_s=0.0)
>>> result["name"], result["repeats"] >= 3
('sum', True)
"""

from __future__ import annotations

import importlib
import json
import os
import pkgutil
import platform
import statistics
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from impep.models.errors import ConfigError

__all__ = [
    "BenchCase",
    "available_groups",
    "load_cases",
    "machine_info",
    "run_case",
    "run_benchmarks",
    "to_markdown",
]


@dataclass
class BenchCase:
    """One benchmark: our kernel, optionally a reference, and how to read the numbers.

    Parameters
    ----------
    name : str
        Case name (unique within its group), e.g. ``"step (10, 360, 90)"``.
    group : str
        Subsystem, the module name under :mod:`impep.reports.benchmarks`.
    run : callable
        Runs our implementation once to completion (JAX code must block on its result).
    reference : callable or None
        Runs the naive or peer implementation once, on the same inputs.
    reference_label : str
        What the reference is (``"NumPy, same equations"``, ``"ahrs Madgwick"``).
    warmup : callable or None
        Called once before timing ``run`` (e.g. to jit-compile); its duration is reported as
        ``compile_s``. When None, the first call of ``run`` is the warm-up.
    unit_label : str
        What one call of ``run`` processes (``"step"``, ``"640x480 frame"``), for rates.
    metrics : callable or None
        Returns extra numbers (``{"rms_deg_ours": ..., "bandwidth_bound_ms": ...}``), called once
        after timing.
    target_ms : float or None
        The issue's target time per call, shown beside the median.
    notes : str
        Anything a reader needs to interpret the case.
    """

    name: str
    group: str
    run: Callable[[], Any]
    reference: Callable[[], Any] | None = None
    reference_label: str = ""
    warmup: Callable[[], Any] | None = None
    unit_label: str = "call"
    metrics: Callable[[], Mapping[str, float]] | None = None
    target_ms: float | None = None
    notes: str = ""
    params: dict[str, Any] = field(default_factory=dict)


def available_groups() -> list[str]:
    """Names of the benchmark modules under :mod:`impep.reports.benchmarks`."""
    import impep.reports.benchmarks as package

    return sorted(m.name for m in pkgutil.iter_modules(package.__path__) if not m.ispkg
                  and not m.name.startswith("_"))


def load_cases(groups: Iterable[str] | None = None, *, quick: bool = False) -> list[BenchCase]:
    """Collect the cases of the named groups (all groups when None).

    Raises
    ------
    ConfigError
        If a group name is unknown.
    """
    known = available_groups()
    chosen = list(groups) if groups else known
    unknown = [g for g in chosen if g not in known]
    if unknown:
        raise ConfigError(f"unknown benchmark group(s) {unknown}; available: {known}")
    cases: list[BenchCase] = []
    for group in chosen:
        module = importlib.import_module(f"impep.reports.benchmarks.{group}")
        cases.extend(module.cases(quick))
    return cases


def _time_calls(fn: Callable[[], Any], repeats: int, min_time_s: float) -> list[float]:
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < repeats or (time.perf_counter() - start) < min_time_s:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        if len(times) >= 10 * repeats:
            break
    return times


def _summary(times: list[float]) -> dict[str, float]:
    ordered = sorted(times)
    q1, q3 = (statistics.quantiles(ordered, n=4)[i] for i in (0, 2)) if len(ordered) > 1 else (
        ordered[0], ordered[0])
    return {
        "median_ms": 1e3 * statistics.median(ordered),
        "iqr_ms": 1e3 * (q3 - q1),
        "min_ms": 1e3 * ordered[0],
        "n": len(ordered),
    }


def run_case(case: BenchCase, *, repeats: int = 10, min_time_s: float = 0.5) -> dict[str, Any]:
    """Time one case (and its reference) and return a JSON-ready result row."""
    t0 = time.perf_counter()
    (case.warmup or case.run)()
    compile_s = time.perf_counter() - t0
    ours = _summary(_time_calls(case.run, repeats, min_time_s))
    row: dict[str, Any] = {
        "group": case.group,
        "name": case.name,
        "unit": case.unit_label,
        "compile_s": compile_s,
        "median_ms": ours["median_ms"],
        "iqr_ms": ours["iqr_ms"],
        "min_ms": ours["min_ms"],
        "repeats": ours["n"],
        "rate_hz": 1e3 / ours["median_ms"] if ours["median_ms"] > 0 else float("inf"),
        "target_ms": case.target_ms,
        "notes": case.notes,
        "params": case.params,
    }
    if case.reference is not None:
        case.reference()  # warm the reference too, so neither pays first-call costs
        ref = _summary(_time_calls(case.reference, max(3, repeats // 3), min_time_s / 2))
        row.update(
            reference=case.reference_label,
            reference_median_ms=ref["median_ms"],
            reference_iqr_ms=ref["iqr_ms"],
            ratio=ref["median_ms"] / ours["median_ms"] if ours["median_ms"] > 0 else None,
        )
    if case.metrics is not None:
        row["metrics"] = {k: float(v) for k, v in case.metrics().items()}
    return row


def machine_info() -> dict[str, Any]:
    """CPU, core count, Python and JAX backend of this machine."""
    info: dict[str, Any] = {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
    }
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as handle:
            for line in handle:
                if line.startswith("model name"):
                    info["cpu_model"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        import jax

        info["jax"] = jax.__version__
        info["jax_backend"] = jax.default_backend()
        info["jax_devices"] = [str(d) for d in jax.devices()]
    except Exception as exc:  # noqa: BLE001 - report, never fail, on a broken JAX install
        info["jax"] = f"unavailable: {exc}"
    return info


def run_benchmarks(
    groups: Iterable[str] | None = None,
    *,
    quick: bool = False,
    out: Path | None = None,
    progress: Callable[[BenchCase, dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Run the cases of ``groups`` and write ``bench.json`` and ``bench.md`` under ``out``.

    Parameters
    ----------
    groups : iterable of str or None
        Benchmark groups to run (all when None).
    quick : bool
        Smaller problems and fewer repeats (about a minute in all).
    out : Path or None
        Folder for ``bench.json`` and ``bench.md``; nothing is written when None.
    progress : callable or None
        Called with each case and its result row as soon as it is measured.

    Returns
    -------
    dict
        ``{"machine": ..., "quick": ..., "results": [row, ...]}``.

    Raises
    ------
    DataError
        If ``out`` cannot be written: checked before the first case runs
        (:func:`impep.reports.build.check_output_folder`).
    """
    if out is not None:
        from impep.models.files import check_output_folder

        out = check_output_folder(out)
    repeats, min_time = (3, 0.2) if quick else (10, 1.0)
    results = []
    for case in load_cases(groups, quick=quick):
        row = run_case(case, repeats=repeats, min_time_s=min_time)
        results.append(row)
        if progress is not None:
            progress(case, row)
    report = {"machine": machine_info(), "quick": quick, "results": results}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
        (out / "bench.md").write_text(to_markdown(report))
    return report


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    return str(value)


def to_markdown(report: Mapping[str, Any]) -> str:
    """Render a benchmark report as a Markdown table with the machine description."""
    machine = report["machine"]
    lines = [
        "# impep bench",
        "",
        f"Machine: {machine.get('cpu_model', machine.get('processor'))}, "
        f"{machine.get('cpu_count')} cores, Python {machine.get('python')}, "
        f"JAX {machine.get('jax')} on {machine.get('jax_backend')}"
        + (" (quick run)" if report.get("quick") else ""),
        "",
        "| group | case | median ms | IQR ms | compile s | target ms | reference | ref median ms"
        " | ratio (ref/ours) | metrics |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in report["results"]:
        metrics = ", ".join(f"{k}={_fmt(v)}" for k, v in row.get("metrics", {}).items())
        lines.append(
            "| " + " | ".join([
                row["group"], row["name"], _fmt(row["median_ms"]), _fmt(row["iqr_ms"]),
                _fmt(row["compile_s"]), _fmt(row.get("target_ms")), row.get("reference", ""),
                _fmt(row.get("reference_median_ms")), _fmt(row.get("ratio")), metrics,
            ]) + " |"
        )
    return "\n".join(lines) + "\n"
