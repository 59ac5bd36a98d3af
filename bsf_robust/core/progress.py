"""Progress of long steps in the ecosystem's style: one-line messages, and rich progress bars
(the library PyMC draws its sampler bar with) on a terminal or in a notebook.

Every stage takes ``progress``: a callable of one message, or None. A :class:`Reporter` is
such a callable that can also draw bars: a loop of known length runs inside :func:`steps`,
which shows a bar when the reporter draws bars (nested loops share one display) and prints
each step's message as a line otherwise, so logs and captured output stay plain text.
"""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field


def interactive(stream=None) -> bool:
    """Whether bars can be drawn: ``stream`` (stderr) is a terminal, or this is a Jupyter
    kernel with ipywidgets (rich draws its live bars there as widgets; without them it only
    warns, so messages stay lines)."""
    shell = sys.modules.get("IPython")
    if shell is not None:
        ipython = shell.get_ipython()
        if ipython is not None and type(ipython).__name__ == "ZMQInteractiveShell":
            return importlib.util.find_spec("ipywidgets") is not None
    stream = stream or sys.stderr
    return bool(getattr(stream, "isatty", lambda: False)())


@dataclass
class Reporter:
    """Messages (``reporter(message)``) and, when ``bars`` (default: :func:`interactive`
    and not quiet), rich bars for :func:`steps`. ``quiet`` silences both."""

    prefix: str = ""
    quiet: bool = False
    bars: bool | None = None
    console: object = None  # a rich Console; default: one on stderr
    _display: object = field(default=None, init=False, repr=False)

    def __post_init__(self):
        if self.bars is None:
            self.bars = not self.quiet and interactive()
        if self.bars and self.console is None:
            from rich.console import Console

            self.console = Console(stderr=True)

    def __call__(self, message: str) -> None:
        if self.quiet:
            return
        if self.bars:  # above the bars, as rich keeps them at the bottom
            self.console.print(f"{self.prefix}{message}", markup=False, highlight=False)
        else:
            print(f"{self.prefix}{message}", file=sys.stderr, flush=True)

    @contextmanager
    def _task(self, total: int, description: str) -> Iterator[Callable[[str], None]]:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        outer = self._display is None
        if outer:
            # The latest step's message last, so a narrow terminal cuts only that.
            self._display = Progress(TextColumn("{task.description}"), BarColumn(),
                                     MofNCompleteColumn(), TimeElapsedColumn(),
                                     TimeRemainingColumn(), TextColumn("{task.fields[message]}"),
                                     console=self.console)
            self._display.start()
        display = self._display
        label = f"{self.prefix}{description}"
        task = display.add_task(label, total=total, message="")

        def advance(message: str = "") -> None:
            display.update(task, advance=1, message=message)
            display.refresh()  # steps are seconds apart: show each one as it happens

        try:
            yield advance
        finally:
            if outer:
                display.stop()
                self._display = None
            else:  # an inner loop's bar goes when it is done; the outer one stays
                display.remove_task(task)


@contextmanager
def steps(progress, total: int, description: str) -> Iterator[Callable[[str], None]]:
    """A loop of ``total`` steps: yields ``advance(message)``, called once per step. With a
    :class:`Reporter` that draws bars, a bar (the message its latest state); otherwise each
    message is passed to ``progress`` (a plain callable, or None for silence)."""
    if isinstance(progress, Reporter) and progress.bars and not progress.quiet:
        with progress._task(total, description) as advance:
            yield advance
        return

    def say(message: str = "") -> None:
        if progress and message:
            progress(message)

    yield say


#: What every stage takes as ``progress``: a callable of one message (a :class:`Reporter`,
#: ``print``, a list's ``append``), or None for silence.
Progress = Callable[[str], None] | None


def say(progress: Progress, message: str) -> None:
    """One message to ``progress``, if there is one."""
    if progress:
        progress(message)
