"""The stages of ``impep demo`` (the main job of the toolkit, end to end).

Each stage is a function ``(out: Path, quick: bool) -> list[str]`` that writes its outputs under
its own sub-folder of ``out`` and returns summary lines. :func:`run_demo` runs them in order,
prints progress, and ends by listing the outputs and the summary.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

__all__ = ["STAGES", "run_demo"]


def _doctor(out: Path, quick: bool) -> list[str]:
    from experiments.commands.doctor import run_checks

    checks = run_checks()
    lines = [f"{'OK' if c.ok else '--'}  {c.name}: {c.detail}" for c in checks]
    (out / "doctor.txt").write_text("\n".join(lines) + "\n")
    required = [c for c in checks if c.required]
    ok = sum(c.ok for c in required)
    backends = sum(c.ok for c in checks if not c.required)
    return [f"installation: {ok}/{len(required)} required packages OK, "
            f"{backends} hardware back ends load (doctor.txt)"]


STAGES: list[tuple[str, Callable[[Path, bool], list[str]]]] = [
    ("installation check", _doctor),
]


def run_demo(out: Path, *, quick: bool = False) -> int:
    """Run every demo stage, writing under ``out``; return the exit status."""
    from rich.console import Console

    console = Console()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary: list[str] = []
    for number, (title, stage) in enumerate(STAGES, start=1):
        console.rule(f"[bold]{number}/{len(STAGES)} {title}")
        start = time.perf_counter()
        stage_out = out / f"{number:02d}-{title.replace(' ', '-')}"
        stage_out.mkdir(parents=True, exist_ok=True)
        lines = stage(stage_out, quick)
        console.print(f"done in {time.perf_counter() - start:.1f} s -> {stage_out}")
        summary.extend(lines)
    (out / "summary.txt").write_text("\n".join(summary) + "\n")
    console.rule("[bold]summary")
    for line in summary:
        console.print(line)
    console.print(f"all outputs under {out.resolve()}")
    return 0
