"""Progress in the ecosystem's style: rich bars on a terminal (nested loops share one
display), plain lines when the output is not a terminal, nothing with --quiet."""

from __future__ import annotations

import io

from rich.console import Console

from bsf_robust.core.progress import Reporter, interactive, steps
from bsf_robust.workflow.cli import main


def test_without_a_terminal_messages_are_plain_lines(capsys):
    reporter = Reporter(prefix="stage: ")
    assert not interactive() and reporter.bars is False  # pytest captures stderr
    with steps(reporter, 2, "loop") as advance:
        advance("first")
        advance("second")
    reporter("done")
    assert capsys.readouterr().err == "stage: first\nstage: second\nstage: done\n"


def test_quiet_prints_nothing(capsys):
    reporter = Reporter(quiet=True, bars=True)
    with steps(reporter, 1, "loop") as advance:
        advance("step")
    reporter("message")
    assert capsys.readouterr().err == ""


def test_plain_callables_and_none_get_the_messages():
    seen = []
    with steps(seen.append, 2, "loop") as advance:
        advance("a")
        advance()  # a step without a message says nothing
    with steps(None, 1, "loop") as advance:
        advance("ignored")
    assert seen == ["a"]


def test_bars_on_a_terminal_nest_in_one_display():
    out = io.StringIO()
    reporter = Reporter(prefix="all: ", bars=True,
                        console=Console(file=out, force_terminal=True, width=120))
    with steps(reporter, 2, "outer") as outer:
        with steps(reporter, 3, "inner") as inner:
            for k in range(3):
                inner(f"item {k}")
        reporter("a line above the bars")
        outer("one")
        outer("two")
    text = out.getvalue()
    assert "all: outer" in text and "two" in text and "2/2" in text
    assert "all: inner" in text and "item 2" in text and "3/3" in text
    assert "all: a line above the bars" in text
    assert reporter._display is None  # the display is gone when the outer loop ends


def test_cli_progress_is_plain_text_when_piped(tmp_path, capsys):
    assert main(["optimize", "--cycle", "4:6", "--out", str(tmp_path / "plan")]) == 0  # 6-day fn
    err = capsys.readouterr().err
    assert "optimize: cycle 4 d: Solve_Succeeded" in err
    assert "\x1b[" not in err  # no terminal control codes in logs
