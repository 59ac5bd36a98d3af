"""The pipeline's logic with a fake stage runner (fast), artefact manifests and source hashes,
then one end-to-end `bsf-robust all --quick`: reuse, the report in a real headless browser,
and the notebooks."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

import bsf_robust.workflow.artefacts as artefacts
from bsf_robust.core.errors import InputError, NumericalError
from bsf_robust.core.io import PACKAGE, source_hash
from bsf_robust.core.settings import to_dict
from bsf_robust.workflow.artefacts import Artefact, Manifest
from bsf_robust.workflow.cli import main
from bsf_robust.workflow.pipeline import PipelineSettings, pipeline_steps, run_pipeline
from tests.conftest import DATA, REPO

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@dataclass(frozen=True, eq=False)
class FakeArtefact(Artefact):
    """Writes one text file naming its step and the keys of what it read."""

    STAGE = "fake"
    text: str = ""

    def write_files(self, out: Path) -> None:
        (out / "out.txt").write_text(self.text)

    @classmethod
    def read_files(cls, folder, manifest, figures):
        return cls(manifest, figures, (folder / "out.txt").read_text())


class FakeRunner:
    """Records which steps ran; fails at a chosen step. ``stamp`` makes every output differ
    from the last (as a solve time in a summary does); without it, reruns repeat bytes."""

    def __init__(self, fail_at: str | None = None, error: Exception | None = None,
                 stamp: bool = False):
        self.ran: list[str] = []
        self.fail_at, self.error, self.stamp = fail_at, error, stamp

    def __call__(self, step, settings, inputs, log):
        self.ran.append(step.name)
        if step.name == self.fail_at:
            raise self.error
        stamp = f" {id(self)}" if self.stamp else ""
        return FakeArtefact(Manifest(step.stage, to_dict(step.settings), inputs), {},
                            f"{step.name} {sorted(inputs.items())}{stamp}\n")


@pytest.fixture()
def fake_run(tmp_path):
    data = tmp_path / "census.csv"
    shutil.copy(DATA, data)
    settings = PipelineSettings(quick=True, data=str(data), out=str(tmp_path / "run"),
                                reports=str(tmp_path / "reports"))
    runner = FakeRunner()
    assert set(run_pipeline(settings, runner).values()) == {"ran"}
    return settings, runner


ALL = ["data", "calibrate", "sensitivity", "nominal", "mean", "cvar", "chance", "evaluate",
       "cycle", "room", "feeds", "design", "season", "report"]
#: The steps after the evaluation that read the posterior: operations, the design step and
#: the season.
OPERATIONS = ["cycle", "room", "feeds", "design", "season"]


def test_every_step_runs_once_then_is_reused(fake_run):
    settings, runner = fake_run
    assert runner.ran == ALL
    again = FakeRunner()
    assert set(run_pipeline(settings, again).values()) == {"reused"}
    assert again.ran == []


def test_corrupt_artefact_reruns_its_step_and_the_steps_that_read_it(fake_run):
    settings, _ = fake_run
    target = Path(settings.out) / "mean" / "out.txt"
    target.write_text("tampered\n")
    runner = FakeRunner(stamp=True)
    run_pipeline(settings, runner)
    assert runner.ran == ["mean", "evaluate", "report"]
    assert target.read_text().startswith("mean ")


def test_rerun_that_repeats_its_bytes_changes_nothing_downstream(fake_run):
    settings, _ = fake_run
    target = Path(settings.out) / "mean" / "out.txt"
    original = target.read_text()
    target.write_text("tampered\n")
    runner = FakeRunner()
    run_pipeline(settings, runner)
    assert runner.ran == ["mean"]
    assert target.read_text() == original


def test_changed_input_file_reruns_what_reads_it(fake_run):
    settings, _ = fake_run
    with open(settings.data, "a") as fh:
        fh.write("\n")
    runner = FakeRunner()
    run_pipeline(settings, runner)
    # data and calibrate read the census; everything downstream of calibrate follows.
    assert runner.ran == ["data", "calibrate", "mean", "cvar", "chance", "evaluate",
                          *OPERATIONS, "report"]


def test_changed_setting_reruns_only_the_steps_it_enters(fake_run):
    settings, _ = fake_run
    runner = FakeRunner()
    run_pipeline(PipelineSettings(**{**settings.__dict__, "seed": 5}), runner)
    # The seed enters calibration, sensitivity, the scenario plans and evaluation, not the data
    # check or the nominal plan.
    assert runner.ran == ["calibrate", "sensitivity", "mean", "cvar", "chance", "evaluate",
                          *OPERATIONS, "report"]


def test_changed_source_code_reruns_everything(fake_run, monkeypatch):
    settings, _ = fake_run
    monkeypatch.setattr(artefacts, "current_source", lambda: "another version of the code")
    runner = FakeRunner()
    run_pipeline(settings, runner)
    assert runner.ran == ALL


def test_source_hash_follows_every_source_file(tmp_path):
    package = tmp_path / "bsf_robust"
    shutil.copytree(PACKAGE, package, ignore=shutil.ignore_patterns("__pycache__"))
    original = before = source_hash(package)
    assert before == source_hash(package)  # deterministic
    for layer_file in ("model/equations.py", "core/errors.py"):  # every layer counts
        changed = package / layer_file
        changed.write_text(changed.read_text() + "\n# changed\n")
        assert source_hash(package) != before
        before = source_hash(package)
    assert source_hash(PACKAGE) == original  # the copy was the installed code


@pytest.mark.parametrize("error", [NumericalError("IPOPT failed: Infeasible_Problem_Detected"),
                                   InputError("bad factor", "space.toml", 3)])
def test_failed_step_names_step_and_cause_and_keeps_earlier_artefacts(fake_run, error):
    settings, _ = fake_run
    run = Path(settings.out)
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    (run / "sensitivity" / "manifest.json").unlink()  # force the step to run
    runner = FakeRunner(fail_at="sensitivity", error=error)
    with pytest.raises(type(error)) as caught:
        run_pipeline(settings, runner)
    message = str(caught.value)
    assert "step 'sensitivity'" in message and str(error).split(": ")[-1] in message
    assert runner.ran == ["sensitivity"]  # data and calibrate reused, nothing after ran
    for path, content in before.items():
        if path.name != "manifest.json" or path.parent.name != "sensitivity":
            assert path.read_bytes() == content


def test_interrupted_save_leaves_the_folder_as_it_was(tmp_path):
    folder = tmp_path / "artefact"
    FakeArtefact(Manifest("fake", {}, {}), {"figure.png": b"png"}, "first\n").save(folder)
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    loaded = FakeArtefact.load(folder)
    assert loaded.figures == {"figure.png": b"png"} and loaded.manifest.files

    @dataclass(frozen=True, eq=False)
    class Broken(FakeArtefact):
        def write_files(self, out: Path) -> None:
            super().write_files(out)  # out.txt is written (into the staging folder) ...
            raise KeyboardInterrupt  # ... and then the user presses Ctrl-C

    with pytest.raises(KeyboardInterrupt):
        Broken(Manifest("fake", {}, {}), {}, "second\n").save(folder)
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["artefact"]  # no staging folder left
    with pytest.raises(InputError, match="a fake artefact, expected optimize"):
        from bsf_robust.workflow.stages import PlanArtefact

        PlanArtefact.load(folder)


def test_pipeline_imports_no_cli():
    code = ("import sys, bsf_robust.workflow.pipeline; "
            "sys.exit(1 if 'bsf_robust.workflow.cli' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


def test_quick_and_full_steps_share_names_and_differ_in_size():
    quick = {s.name: s for s in pipeline_steps(PipelineSettings(quick=True))}
    full = {s.name: s for s in pipeline_steps(PipelineSettings())}
    assert list(quick) == list(full) == ALL
    assert quick["calibrate"].settings.draws < full["calibrate"].settings.draws
    assert full["calibrate"].settings.draws == 1000  # the CalibrationSettings default


def test_a_quick_run_leaves_the_committed_report_alone():
    """Issue 37: ``all --quick`` in a checkout wrote reports/ (the committed report of the
    full run) and left the tree dirty; its run and report now go to runs/quick (ignored by
    git), the full run's to runs/all and reports/, and given folders are kept."""
    quick, full = PipelineSettings(quick=True), PipelineSettings()
    assert (quick.out, quick.reports) == ("runs/quick", "runs/quick/report")
    assert (full.out, full.reports) == ("runs/all", "reports")
    assert PipelineSettings(quick=True, out="x", reports="y").reports == "y"
    assert PipelineSettings(quick=True, out="x").reports == "x/report"
    ignored = (REPO / ".gitignore").read_text().split()
    assert "runs/" in ignored


def test_every_plan_of_a_posterior_is_planned_over_new_cages():
    """Issue 36: each optimize step of ``all`` that reads the posterior plans over its new
    cages (CVaR by default; quick, the operations decisions in mean mode), never on the
    parameter set; the one step without a posterior is the paper's nominal OCP."""
    for quick in (True, False):
        for step in pipeline_steps(PipelineSettings(quick=quick)):
            if step.stage != "optimize":
                continue
            mode = step.settings.ocp.mode
            assert (mode != "nominal") == ("calibrate" in step.after), (quick, step.name, mode)
            if not quick and step.name in ("cycle", "room", "feeds"):
                assert mode == "cvar", step.name


# -- one end-to-end run ---------------------------------------------------------------------


def test_quick_pipeline_writes_every_artefact_then_reuses(quick_run, capsys):
    run, reports, args = quick_run
    for stage, files in (("calibrate", ("posterior.nc", "summary.csv", "diagnostics.json")),
                         ("nominal", ("schedule.csv", "summary.json")),
                         ("evaluate", ("evaluation.json", "value_of_information.json"))):
        manifest = json.loads((run / stage / "manifest.json").read_text())
        assert set(files) <= set(manifest["files"])
    assert (reports / "report.html").exists() and (reports / "report.md").exists()
    md = (reports / "report.md").read_text()
    assert "## Plausibility against the literature" in md and "Macavei et al. 2020" in md
    assert 'a cage without feed ("none") lay more than one with water' in md
    assert "## Operations: cycle length, a room of cages, the feed" in md
    cycle = json.loads((run / "cycle" / "summary.json").read_text())
    assert [r["cycle_days"] for r in cycle["cycle_search"]] == list(range(4, 15))
    assert all("held_out" in r for r in cycle["cycle_search"])
    assert set(json.loads((run / "feeds" / "summary.json").read_text())["feeds"]) == {
        "none", "water", "agar", "milk"}
    capsys.readouterr()
    assert main(args) == 0
    assert "ran: none" in capsys.readouterr().out


def test_report_command_renders_the_same_report(quick_run, tmp_path):
    run, reports, _ = quick_run
    assert main(["report", "--run", str(run), "--out", str(tmp_path / "again")]) == 0
    for name in ("report.md", "report.html"):
        assert (tmp_path / "again" / name).read_bytes() == (reports / name).read_bytes()
    assert Manifest.read(tmp_path / "again").key == Manifest.read(reports).key


def _ordered(value):
    """A JSON value with every object as its list of (key, value) pairs: equal only if the
    keys come in the same order too."""
    if isinstance(value, dict):
        return [(k, _ordered(v)) for k, v in value.items()]
    if isinstance(value, list):
        return [_ordered(v) for v in value]
    return value


def test_typed_payloads_round_trip_every_file_of_the_run(quick_run):
    """Every plan's summary.json and the design's design.json, read into their typed records
    and written back through the JSON form: the same keys in the same order with the same
    values, and the same bytes (a field mapped to the wrong key, or one dropped, fails)."""
    from bsf_robust.core.jsonform import JsonRecord
    from bsf_robust.workflow.stages import DesignArtefact, PlanArtefact

    run, _, _ = quick_run
    kinds = {"optimize": PlanArtefact, "design": DesignArtefact}
    seen = []
    for folder in sorted(p.parent for p in run.glob("*/manifest.json")):
        kind = kinds.get(Manifest.read(folder).stage)
        if kind is None:
            continue
        artefact = kind.load(folder)
        for name, file in kind.FILES:
            if not file.endswith(".json"):
                continue
            record, text = getattr(artefact, name), (folder / file).read_text()
            assert isinstance(record, JsonRecord), (folder.name, type(record))
            doc = json.loads(text)
            assert record.to_json() == doc and _ordered(record.to_json()) == _ordered(doc)
            assert json.dumps(record.to_json(), indent=2, default=str) == text
            seen.append(f"{folder.name}/{file}")
    assert {"nominal/summary.json", "cvar/summary.json", "cycle/summary.json",
            "room/summary.json", "feeds/summary.json", "design/design.json"} <= set(seen)


def test_a_summary_with_an_unknown_or_missing_key_is_an_input_error(quick_run, tmp_path):
    """A plan's summary.json that does not match its record names the file and the key."""
    from bsf_robust.workflow.stages import PlanArtefact

    run, _, _ = quick_run
    for change, words in ((lambda d: d | {"egg_mass_g": 1.0}, "unknown key(s) egg_mass_g"),
                          (lambda d: {k: v for k, v in d.items() if k != "objective"},
                           "missing key(s) objective"),
                          (lambda d: d | {"held_out": d["held_out"] | {"draws_used": 3}},
                           "unknown key(s) held_out.draws_used")):
        folder = tmp_path / f"cvar_{len(list(tmp_path.iterdir()))}"
        shutil.copytree(run / "cvar", folder)
        doc = json.loads((folder / "summary.json").read_text())
        (folder / "summary.json").write_text(json.dumps(change(doc)))
        with pytest.raises(InputError, match=r"summary\.json") as err:
            PlanArtefact.load(folder)
        assert words in str(err.value) and str(folder / "summary.json") in str(err.value)


def test_quick_posterior_learns_what_the_data_reach_and_no_more(quick_run):
    """The shipped census comes from the reference world (its provenance says so), with
    cages up to 32 C. Both sides of identification, against that world's truth: the energy
    curve's limb acts at 25-32 C, so its interval holds the truth and is far narrower than
    the prior; the egg curve's acts above about 33 C, so it keeps about its prior width (no
    false certainty); cage_sd is covered; the rate constants are covered and the
    well-identified ones shrink far below the prior's sigma_log 0.3. Intervals are central
    98 % ones: this is one realisation, and the coverage rate itself is what
    benchmarks/sbc_curves.py measures."""
    import numpy as np

    from bsf_robust.inference.priors import LIMB_NAMES
    from bsf_robust.model.census import World
    from bsf_robust.model.equations import THETA_INDEX
    from bsf_robust.workflow.stages import PosteriorArtefact

    run, _, _ = quick_run
    posterior = PosteriorArtefact.load(run / "calibrate")
    diag = posterior.diagnostics
    assert "data/worlds/reference.toml" in diag["provenance"][0]
    world = World.load(REPO / "data" / "worlds" / "reference.toml")
    truth = world.params.dynamic() | {n: float(world.params.theta()[THETA_INDEX[n]])
                                      for n in LIMB_NAMES} | {"cage_sd": world.cage_sd}
    post = posterior.idata.posterior

    def interval(name):
        return np.quantile(post[name].values.ravel(), [0.01, 0.99])

    def width_ratio(name):
        return float(post[name].values.std()) / diag["priors"][name]["sd"]

    for name in ("T_let_energy", "dT_energy", "T_let_egg", "dT_egg", "cage_sd"):
        lo, hi = interval(name)
        assert lo <= truth[name] <= hi, (name, lo, hi, truth[name])
    assert width_ratio("T_let_energy") < 0.2 and width_ratio("dT_energy") < 0.2
    assert width_ratio("T_let_egg") > 0.6 and width_ratio("dT_egg") > 0.6
    draws = posterior.draws()
    covered = [interval(n)[0] <= truth[n] <= interval(n)[1] for n in draws.names
               if n not in LIMB_NAMES]
    assert sum(covered) >= 11, dict(zip(draws.names, covered, strict=False))
    sd_log = {n: float(np.log(post[n].values).std()) for n in draws.names}
    assert all(sd_log[n] < 0.15 for n in ("gamma_f", "gamma_m", "eps_f", "eps_m")), sd_log
    assert diag["divergences"] < 0.005 * len(draws)


def test_report_takes_its_numbers_and_settings_from_the_artefacts(quick_run, tmp_path):
    """Edit the recorded settings of a copy of the run: the report follows them."""
    from bsf_robust.workflow.report import RunArtefacts, render

    run, _, _ = quick_run
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    for stage, key, value in (("calibrate", "prior_sigma_log", 0.47),
                              ("sensitivity", "spread", 0.25)):
        path = copy / stage / "manifest.json"
        doc = json.loads(path.read_text())
        doc["settings"][key] = value
        path.write_text(json.dumps(doc))
    diag_path = copy / "calibrate" / "diagnostics.json"
    diag = json.loads(diag_path.read_text())
    diag["max_r_hat"] = 1.2345
    diag_path.write_text(json.dumps(diag))
    text = render(RunArtefacts.load(copy)).markdown
    assert "sigma_log 0.47" in text and "sigma_log 0.3" not in text
    assert "±25%" in text and "±30%" not in text
    assert "worst R-hat 1.234" in text
    evaluation = json.loads((run / "evaluate" / "evaluation.json").read_text())
    assert f"{evaluation['benchmark']['mean']:.1f}" in text
    assert "| calibrate | draws | 150 |" in text  # the settings table, readable


def test_the_report_opens_with_the_plan_to_run(quick_run):
    """Issue 36: a decision tool names one plan. The report's first section is the CVaR
    plan (optimize's default given a posterior) with its held-out mean and p05 against the
    benchmark's from evaluation.json, what the design step recommends, and the daily table
    of exactly that schedule; ``--plan`` names another, and an unknown label is refused."""
    from bsf_robust.model.schedule import Schedule
    from bsf_robust.workflow.report import ReportSettings, RunArtefacts, render

    run, _, _ = quick_run
    artefacts = RunArtefacts.load(run)
    text = render(artefacts).markdown
    # After whether the model follows the record (issue 38: before any plan), the plan.
    sections = text.split("\n## ")[1:]
    assert sections[0].startswith("Does the model follow the record?")
    first = sections[1]
    assert first.startswith("The plan to run: cvar0.1")
    evaluation = json.loads((run / "evaluate" / "evaluation.json").read_text())
    cvar, bench = evaluation["cvar0.1"], evaluation["benchmark"]
    for number in (cvar["mean"], bench["mean"], cvar["p05"], bench["p05"]):
        assert f"{number:.1f}" in first
    design = json.loads((run / "design" / "design.json").read_text())
    assert (design["recommended"] or "finds no experiment") in first
    schedule = Schedule.load(run / "cvar" / "schedule.csv")
    rows = [line for line in first.splitlines() if line.startswith("| ") and
            line.split("|")[1].strip().isdigit()]
    assert [float(r.split("|")[2]) for r in rows] == pytest.approx(
        schedule.temperature_c, abs=0.051)
    other = render(artefacts, settings=ReportSettings(plan="mean")).markdown
    assert other.split("\n## ")[2].startswith("The plan to run: mean")
    with pytest.raises(InputError, match="no such plan"):
        render(artefacts, settings=ReportSettings(plan="cvar0.3"))


HARNESS = """<!DOCTYPE html><html><body><iframe id="r" src="report.html" width="1200"
height="900"></iframe><script>
document.getElementById('r').onload = () => {
  const d = document.getElementById('r').contentDocument;
  const imgs = [...d.images];
  const links = [...d.querySelectorAll('a[href]')];
  const broken = links.filter(a => {
    const h = a.getAttribute('href');
    return h.startsWith('#') ? !d.getElementById(h.slice(1)) : true;
  });
  document.body.setAttribute('data-result', JSON.stringify({
    title: d.title, sections: d.querySelectorAll('h2').length, tables: d.querySelectorAll(
    'table').length, images: imgs.length,
    unloaded: imgs.filter(i => !(i.complete && i.naturalWidth > 0)).length,
    links: links.length, broken: broken.length}));
};
</script></body></html>"""


@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (.ci/run installs it)")
def test_report_renders_in_headless_chromium(quick_run, tmp_path):
    _, reports, _ = quick_run
    page = tmp_path / "report.html"
    shutil.copy(reports / "report.html", page)
    (tmp_path / "harness.html").write_text(HARNESS)
    proc = subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
         "--no-first-run", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}",
         "--allow-file-access-from-files", "--virtual-time-budget=10000", "--dump-dom",
         (tmp_path / "harness.html").as_uri()],
        capture_output=True, text=True, timeout=120, check=False)
    marker = 'data-result="'
    assert marker in proc.stdout, proc.stderr[-2000:]
    raw = proc.stdout.split(marker, 1)[1].split('"', 1)[0]
    result = json.loads(raw.replace("&quot;", '"'))
    assert result["title"] == "bsf-robust report"
    # Every section of the markdown report is a heading of the page (the verdict, the plan to
    # run, the design and what the plans' gain rests on among them), every table a table.
    markdown = (reports / "report.md").read_text()
    assert result["sections"] == markdown.count("\n## ") >= 13
    assert result["tables"] == len(re.findall(r"^\|(?: *:?-+:? *\|)+$", markdown, re.M)) >= 15
    assert result["images"] >= 13 and result["unloaded"] == 0
    assert result["links"] >= 8 and result["broken"] == 0


def test_markdown_report_links_exist(quick_run):
    _, reports, _ = quick_run
    text = (reports / "report.md").read_text()
    links = [part.split(")", 1)[0] for part in text.split("](")[1:]]
    assert len(links) >= 11
    assert all((reports / link).exists() for link in links)


NOTEBOOKS = sorted((REPO / "notebooks").glob("[0-9][0-9]_*.ipynb"))


def test_the_ten_tutorials_are_there():
    assert [p.stem[:2] for p in NOTEBOOKS] == ["01", "02", "03", "04", "05", "06", "07", "08",
                                               "09", "10"]


def _execute(notebook: Path, root: Path) -> tuple[object, float]:
    import nbformat
    from nbclient import NotebookClient

    stored = nbformat.read(notebook, as_version=4)
    work = root / notebook.stem / "notebooks"
    work.mkdir(parents=True)
    (work.parent / "data").symlink_to(REPO / "data")
    clock = time.perf_counter()
    NotebookClient(stored, timeout=300, kernel_name="python3",
                   resources={"metadata": {"path": str(work)}}).execute()
    return stored, time.perf_counter() - clock


#: The tutorials that plan on a calibration they are given (``BSF_POSTERIOR``), run on the
#: end-to-end run's; the others make what they need and run beside it.
READS_POSTERIOR = [nb for nb in NOTEBOOKS if "BSF_POSTERIOR" in nb.with_suffix(".py").read_text()]
STANDALONE = [nb for nb in NOTEBOOKS if nb not in READS_POSTERIOR]


def _execute_all(notebooks: list[Path], root: Path) -> dict:
    """``notebooks`` run top to bottom with their quick switch, two at a time (each kernel is
    a process of its own; much of a notebook's time is imports and one-thread solves),
    longest first (the calibrating ones) so the two queues end together."""
    from concurrent.futures import ThreadPoolExecutor

    calibrating = ("05", "02", "07", "08", "09")
    order = sorted(notebooks, key=lambda nb: nb.stem[:2] not in calibrating)
    with ThreadPoolExecutor(max_workers=2) as pool:
        done = dict(zip(order, pool.map(lambda nb: _execute(nb, root), order), strict=True))
    for notebook, (_, seconds) in done.items():
        print(f"{notebook.stem}: {seconds:.1f} s")
    return done


@pytest.fixture(scope="session")
def standalone_notebooks(tmp_path_factory):
    """The tutorials that need no posterior, run while the end-to-end run is made."""
    return _execute_all(STANDALONE, tmp_path_factory.mktemp("notebooks"))


@pytest.fixture(scope="session")
def posterior_notebooks(quick_run, tmp_path_factory):
    """The tutorials that plan on a posterior, on the end-to-end run's, as they would read
    ``runs/all/calibrate``."""
    run, _, _ = quick_run
    previous = os.environ.get("BSF_POSTERIOR")
    os.environ["BSF_POSTERIOR"] = str(run / "calibrate")  # the kernels inherit it
    try:
        return _execute_all(READS_POSTERIOR, tmp_path_factory.mktemp("notebooks"))
    finally:
        if previous is None:
            os.environ.pop("BSF_POSTERIOR")
        else:
            os.environ["BSF_POSTERIOR"] = previous


def _ran_top_to_bottom(notebook: Path, executed: dict) -> None:
    """The tutorial, paired with its jupytext .py and stored without outputs, ran without
    an error and showed its figures inline."""
    import jupytext
    import nbformat

    paired = jupytext.read(notebook.with_suffix(".py"))
    stored = nbformat.read(notebook, as_version=4)
    assert [c.source for c in paired.cells] == [c.source for c in stored.cells], \
        "notebook and its .py pair differ: run jupytext --sync"
    assert not any(c.get("outputs") for c in stored.cells if c.cell_type == "code"), \
        "notebook stored with outputs: strip them (jupytext --to ipynb from the .py)"
    assert any("QUICK = True" in c.source for c in stored.cells if c.cell_type == "code"), \
        "no quick switch"
    ran, _ = executed[notebook]
    outputs = [o for c in ran.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs), "no inline figure"


@pytest.mark.slow
@pytest.mark.parametrize("notebook", STANDALONE, ids=[p.stem for p in STANDALONE])
def test_notebook_runs_top_to_bottom(notebook, standalone_notebooks):
    _ran_top_to_bottom(notebook, standalone_notebooks)


@pytest.mark.parametrize("notebook", READS_POSTERIOR, ids=[p.stem for p in READS_POSTERIOR])
def test_notebook_on_the_runs_posterior_runs_top_to_bottom(notebook, posterior_notebooks):
    _ran_top_to_bottom(notebook, posterior_notebooks)


def test_tutorials_plan_with_a_calibration_found_or_made_once(tmp_path, monkeypatch, paper):
    """calibrated_folder: the given folder when it holds a posterior, else the quick folder,
    calibrated (here a fake) only when that is empty too."""
    from bsf_robust.workflow.stages import calibrate as stages

    calls = []

    class Fake:
        def save(self, folder):
            folder.mkdir()
            (folder / "posterior.nc").write_text("fake")

    monkeypatch.setattr(stages, "run_calibrate", lambda *a, **k: calls.append(a) or Fake())
    given, quick = tmp_path / "given", tmp_path / "quick"
    assert stages.calibrated_folder(given, DATA, paper, quick) == quick
    assert stages.calibrated_folder(given, DATA, paper, quick) == quick
    assert len(calls) == 1 and calls[0][0].draws == 100  # calibrated once, then reused
    Fake().save(given)
    assert stages.calibrated_folder(given, DATA, paper, quick) == given
