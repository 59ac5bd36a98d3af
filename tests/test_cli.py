"""`bsf-robust simulate`: the benchmark end to end, and every kind of bad input."""

from __future__ import annotations

import csv
import subprocess
import sys

import pytest

from bsf_robust.model.equations import STATE_NAMES
from bsf_robust.workflow.cli import main
from tests.conftest import REPO

GOOD = "day,temperature_c,light_h\n0,25,16\n1,30,12\n2,35,8\n"


def read_csv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_benchmark_csv(tmp_path, capsys):
    out = tmp_path / "bench.csv"
    assert main(["simulate", "--temperature", "25", "--light", "16", "--days", "14",
                 "--out", str(out)]) == 0
    rows = read_csv(out)
    assert list(rows[0]) == ["day", "temperature_c", "light_h", *STATE_NAMES, "females_alive",
                             "males_alive"]
    assert [int(r["day"]) for r in rows] == list(range(15))
    assert float(rows[-1]["egg_mass_mg"]) == pytest.approx(444.4, rel=0.01)
    assert rows[-1]["temperature_c"] == ""  # no climate after the last day
    printed = capsys.readouterr().out
    assert "egg_mass_mg: 444.36" in printed and "sum_light_h: 224" in printed


def test_default_prints_readable_table(capsys):
    assert main(["simulate"]) == 0
    out = capsys.readouterr().out
    assert "egg mass (mg)" in out and "444.37" in out


def test_schedule_feed_params_and_plot(tmp_path, paper):
    schedule = tmp_path / "s.csv"
    schedule.write_text(GOOD)
    params = tmp_path / "p.toml"
    paper.with_dynamic(k_ovi=0.0).save(params)
    out, plot = tmp_path / "o.csv", tmp_path / "o.png"
    assert main(["simulate", "--schedule", str(schedule), "--feed", "milk", "--n0", "100",
                 "--params", str(params), "--out", str(out), "--plot", str(plot)]) == 0
    rows = read_csv(out)
    assert len(rows) == 4 and float(rows[0]["N_f_young"]) == 100.0
    assert float(rows[-1]["egg_mass_mg"]) == 0.0  # k_ovi = 0 from the parameter file
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


BAD_SCHEDULES = {
    "missing_column": ("day,temperature_c\n0,25\n", ":1", "missing column(s) light_h"),
    "non_numeric": ("day,temperature_c,light_h\n0,25,16\n1,warm,16\n", ":3", "not a number"),
    "gap_in_days": ("day,temperature_c,light_h\n0,25,16\n2,25,16\n", ":3", "without gaps"),
    "temperature_high": ("day,temperature_c,light_h\n0,41,16\n", ":2", "temperature_c"),
    "light_low": ("day,temperature_c,light_h\n0,25,16\n1,25,1\n", ":3", "light_h"),
    "nan_cell": ("day,temperature_c,light_h\n0,nan,16\n", ":2", "finite"),
    "short_row": ("day,temperature_c,light_h\n0,25\n", ":2", "cells"),
    "empty": ("", ":1", "empty file"),
    "header_only": ("day,temperature_c,light_h\n", ":2", "no schedule rows"),
}


@pytest.mark.parametrize("case", sorted(BAD_SCHEDULES))
def test_bad_schedule_exit_2_one_line_nothing_written(tmp_path, capsys, case):
    text, line, problem = BAD_SCHEDULES[case]
    schedule = tmp_path / f"{case}.csv"
    schedule.write_text(text)
    out = tmp_path / "out.csv"
    out.write_text("precious\n")
    assert main(["simulate", "--schedule", str(schedule), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert f"{schedule}{line}" in err and problem in err
    assert out.read_text() == "precious\n"  # not overwritten
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([schedule.name, "out.csv"])


@pytest.mark.parametrize("args, problem", [
    (["--n0", "-5"], "--n0 must be > 0, got -5"),
    (["--feed", "soup"], "invalid choice: 'soup'"),
    (["--temperature", "45"], "--temperature must be <= 40, got 45"),
    (["--light", "0"], "--light must be >= 2, got 0"),
    (["--days", "0"], "--days must be >= 1, got 0"),
    (["--steps-per-day", "0"], "--steps-per-day must be >= 1, got 0"),
    (["--schedule", "nope.csv"], "nope.csv"),
    (["--params", "nope.toml"], "nope.toml: file not found"),
    (["--schedule", "x.csv", "--days", "3"], "not both"),
    (["--temperature", "hot"], "invalid float value"),
])
def test_bad_arguments_exit_2(tmp_path, capsys, args, problem):
    out = tmp_path / "out.csv"
    assert main(["simulate", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and problem in err
    assert not out.exists()


@pytest.mark.slow
def test_installed_entry_point_has_no_traceback(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("day,temperature_c,light_h\n0,25,99\n")
    proc = subprocess.run([sys.executable, "-m", "bsf_robust", "simulate", "--schedule", str(bad)],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and f"{bad}:2" in proc.stderr
    help_text = subprocess.run([sys.executable, "-m", "bsf_robust", "simulate", "--help"],
                               capture_output=True, text=True, check=True).stdout
    assert "--schedule" in help_text and "benchmark" in help_text


@pytest.mark.parametrize("command", ["simulate", "optimize", "fit", "calibrate", "sensitivity",
                                     "evaluate"])
def test_non_utf8_parameter_file_is_one_line_exit_2(tmp_path, capsys, command):
    params = tmp_path / "latin1.toml"
    params.write_bytes("# Température de référence\n".encode("latin-1"))
    census = REPO / "data" / "synthetic" / "census.csv"
    extra = {"fit": ["--data", str(census)], "calibrate": ["--data", str(census)],
             "evaluate": ["--schedule", str(census)]}.get(command, [])
    out = tmp_path / "out"
    code = main([command, "--params", str(params), "--out", str(out), *extra])
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert err.splitlines() == [f"bsf-robust: error: {params}: not UTF-8 text (byte 6: invalid "
                                "continuation byte)"]
    assert not out.exists()


def test_every_reader_turns_unreadable_files_into_input_errors(tmp_path):
    from bsf_robust.core.errors import InputError
    from bsf_robust.inference.fit import ResponseData
    from bsf_robust.inference.sensitivity import FactorSpace
    from bsf_robust.model.census import CensusData
    from bsf_robust.model.parameters import ParameterSet
    from bsf_robust.model.schedule import Schedule

    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\xff\xfe\x00")
    for reader in (CensusData.load, ResponseData.load, ParameterSet.load, Schedule.load,
                   FactorSpace.load):
        with pytest.raises(InputError, match="not UTF-8"):
            reader(bad)
        with pytest.raises(InputError, match="is a folder"):
            reader(tmp_path)
        with pytest.raises(InputError, match="file not found"):
            reader(tmp_path / "missing")
