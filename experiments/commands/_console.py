"""The one rich console of the commands, and tables that never cut a number.

On a terminal the console is rich's own (the terminal's width). When the output is not a
terminal (``impep fit ... > fit.log``, ``make demo | tee demo.log``, a test's captured output)
rich would squeeze every table to 80 columns and cut its cells ("1.8…", "visua…"); the console
made here is as wide as any table needs instead (:data:`LOG_WIDTH`), so each table is printed
whole, at its natural width, and each message on one line; rules stay :data:`RULE_WIDTH` wide.
Columns made by :func:`table` fold a cell that does not fit onto the next line instead of
cutting it, so even a narrow terminal shows every digit.
"""

from __future__ import annotations

from typing import IO, Any

from rich.console import Console
from rich.rule import Rule
from rich.table import Table

__all__ = ["LOG_WIDTH", "RULE_WIDTH", "console", "table"]

#: The width of a console that does not write to a terminal: wider than any table impep prints
#: (tables take their natural width; nothing is padded to it).
LOG_WIDTH = 10_000
#: The width of a rule (``console.rule``) written to a file or pipe.
RULE_WIDTH = 100


class _LogConsole(Console):
    """A console writing to a file or a pipe: tables whole, rules of :data:`RULE_WIDTH`."""

    def rule(self, title: Any = "", *, characters: str = "─", style: Any = "rule.line",
             align: Any = "center") -> None:
        self.print(Rule(title=title, characters=characters, style=style, align=align),
                   width=RULE_WIDTH)


def console(*, stderr: bool = False, file: IO[str] | None = None) -> Console:
    """The console for a command's output.

    Parameters
    ----------
    stderr : bool
        Write to standard error instead of standard output.
    file : file, optional
        Write here instead (a test's ``io.StringIO``).

    Returns
    -------
    rich.console.Console
        rich's console when the output is a terminal; otherwise one :data:`LOG_WIDTH` columns
        wide, so that tables are never squeezed and numbers never cut.

    Examples
    --------
    >>> import io
    >>> out = console(file=io.StringIO())
    >>> out.is_terminal, out.width
    (False, 10000)
    >>> out.print(table("parameter", "mean", rows=[["sigma_visual_population", "1.83456789"]]))
    >>> "1.83456789" in out.file.getvalue() and "…" not in out.file.getvalue()
    True
    """
    probe = Console(stderr=stderr, file=file)
    if probe.is_terminal:
        return probe
    return _LogConsole(stderr=stderr, file=file, width=LOG_WIDTH)


def table(*columns: str, rows: list[list[str]] | None = None, justify: dict[str, str] | None = None,
          **options: Any) -> Table:
    """A rich table whose cells are never cut with an ellipsis: a cell too wide for its
    column folds onto the next line.

    Parameters
    ----------
    *columns : str
        The column headers.
    rows : list of list of str, optional
        Rows to add now.
    justify : dict, optional
        A header's justification (``"right"`` for numbers); default left.
    **options
        Passed to :class:`rich.table.Table` (``title``, ``box``, ``caption``, ...).

    Returns
    -------
    rich.table.Table
    """
    result = Table(**options)
    for name in columns:
        result.add_column(name, justify=(justify or {}).get(name, "left"), overflow="fold")
    for row in rows or []:
        result.add_row(*row)
    return result
