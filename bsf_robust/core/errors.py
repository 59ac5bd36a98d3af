"""Errors the CLI turns into exit codes (SPEC section 5): bad input -> 2, numerical failure -> 1."""

from __future__ import annotations


class InputError(ValueError):
    """Bad user input, reported as one line naming the file, line, column and problem."""

    def __init__(self, problem: str, file: str | None = None, line: int | None = None,
                 column: str | None = None):
        self.problem = problem
        self.file = file
        self.line = line
        self.column = column
        super().__init__(self.one_line())

    def one_line(self) -> str:
        where = []
        if self.file is not None:
            where.append(str(self.file) + (f":{self.line}" if self.line is not None else ""))
        if self.column is not None:
            where.append(f"column '{self.column}'")
        return (", ".join(where) + ": " if where else "") + self.problem


class NumericalError(RuntimeError):
    """A solver or integrator failed; the message says which and why."""
