"""Daily climate schedules: piecewise-constant temperature and light, one value per day."""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..core.io import atomic_write_text, read_text
from .equations import LIGHT_BOUNDS_H, LIGHT_DOMAIN_H, TEMPERATURE_BOUNDS_C

SCHEDULE_COLUMNS: tuple[str, ...] = ("day", "temperature_c", "light_h")


@dataclass(frozen=True, eq=False)
class Schedule:
    """Temperature (C) and light (h/d) applied from day k to day k+1, k = 0..n_days-1.

    Values must lie in the model's domain (15-40 C, 0-24 h); schedule files and the optimiser
    use the tighter control bounds (light >= 2 h).
    """

    temperature_c: np.ndarray
    light_h: np.ndarray

    def __post_init__(self):
        temp = np.asarray(self.temperature_c, dtype=float).ravel()
        light = np.asarray(self.light_h, dtype=float).ravel()
        if temp.shape != light.shape or temp.size == 0:
            raise InputError(f"schedule needs equally many temperature and light values (>= 1), "
                             f"got {temp.size} and {light.size}")
        for values, (lo, hi), name in ((temp, TEMPERATURE_BOUNDS_C, "temperature_c"),
                                       (light, LIGHT_DOMAIN_H, "light_h")):
            bad = np.flatnonzero(~np.isfinite(values) | (values < lo) | (values > hi))
            if bad.size:
                raise InputError(f"{name} = {values[bad[0]]} on day {bad[0]} is outside "
                                 f"[{lo:g}, {hi:g}]")
        object.__setattr__(self, "temperature_c", temp)
        object.__setattr__(self, "light_h", light)

    @classmethod
    def constant(cls, temperature_c: float, light_h: float, days: int) -> Schedule:
        if days < 1:
            raise InputError(f"days must be >= 1, got {days}")
        return cls(np.full(days, float(temperature_c)), np.full(days, float(light_h)))

    @classmethod
    def benchmark(cls, days: int = 14) -> Schedule:
        """The paper's benchmark (after Nakamura 2016): constant 25 C and 16 h light."""
        return cls.constant(25.0, 16.0, days)

    @property
    def n_days(self) -> int:
        return self.temperature_c.size

    @property
    def sum_temperature_cd(self) -> float:
        """Sum T of Table III, in degree days."""
        return float(self.temperature_c.sum())

    @property
    def sum_light_h(self) -> float:
        """Sum tau of Table III, in hours of light."""
        return float(self.light_h.sum())

    def controls(self) -> np.ndarray:
        """Controls as a (2, n_days) array, rows (temperature_c, light_h)."""
        return np.vstack([self.temperature_c, self.light_h])

    def to_csv_text(self) -> str:
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(SCHEDULE_COLUMNS)
        for day, temp, light in zip(range(self.n_days), self.temperature_c, self.light_h,
                                    strict=True):
            writer.writerow([day, repr(float(temp)), repr(float(light))])
        return out.getvalue()

    def save(self, path: str | Path) -> None:
        atomic_write_text(path, self.to_csv_text())

    @classmethod
    def load(cls, path: str | Path) -> Schedule:
        """Read a schedule CSV; every problem is an :class:`InputError` naming file and line."""
        path = Path(path)
        rows = list(csv.reader(io.StringIO(read_text(path))))
        if not rows:
            raise InputError("empty file (expected header day,temperature_c,light_h)", str(path), 1)
        header = [h.strip() for h in rows[0]]
        missing = [c for c in SCHEDULE_COLUMNS if c not in header]
        if missing:
            raise InputError(f"missing column(s) {', '.join(missing)} in header", str(path), 1)
        index = {c: header.index(c) for c in SCHEDULE_COLUMNS}
        data = [(n, r) for n, r in enumerate(rows[1:], start=2) if any(c.strip() for c in r)]
        if not data:
            raise InputError("no schedule rows after the header", str(path), 2)
        temps, lights = [], []
        for expected_day, (line, row) in enumerate(data):
            if len(row) != len(header):
                raise InputError(f"{len(row)} cells, header has {len(header)}", str(path), line)
            cell = {c: _number(row[index[c]], str(path), line, c) for c in SCHEDULE_COLUMNS}
            if cell["day"] != expected_day:
                raise InputError(f"day {cell['day']:g} where day {expected_day} was expected "
                                 "(days must run 0, 1, 2, ... without gaps)", str(path), line,
                                 "day")
            for column, (lo, hi) in (("temperature_c", TEMPERATURE_BOUNDS_C),
                                     ("light_h", LIGHT_BOUNDS_H)):
                if not lo <= cell[column] <= hi:
                    raise InputError(f"{cell[column]:g} is outside [{lo:g}, {hi:g}]", str(path),
                                     line, column)
            temps.append(cell["temperature_c"])
            lights.append(cell["light_h"])
        return cls(np.array(temps), np.array(lights))


def _number(text: str, file: str, line: int, column: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"'{text.strip()}' is not a number", file, line, column) from None
    if not math.isfinite(value):
        raise InputError(f"'{text.strip()}' is not a finite number", file, line, column)
    return value
