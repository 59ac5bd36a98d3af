"""`bsf-robust all --quick`: artefact reuse, corrupt artefacts, failures, the report in a real
headless browser, and the notebooks."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from bsf_robust.errors import NumericalError
from bsf_robust.pipeline import freshness, pipeline_steps, run_pipeline
from tests.conftest import REPO

DATA = REPO / "data" / "synthetic" / "census.csv"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("all")
    run, reports = root / "run", root / "reports"
    outcome = run_pipeline(run, DATA, reports, quick=True, log=lambda msg: None)
    return run, reports, outcome


def test_quick_pipeline_runs_every_step_then_reuses(quick_run):
    run, reports, outcome = quick_run
    assert set(outcome.values()) == {"ran"} and len(outcome) == 8
    for name in ("posterior.nc", "summary.csv"):
        assert (run / "calibrate" / name).exists()
    assert (reports / "report.html").exists() and (reports / "report.md").exists()
    again = run_pipeline(run, DATA, reports, quick=True, log=lambda msg: None)
    assert set(again.values()) == {"reused"}


def test_corrupt_artefact_is_rebuilt_with_its_dependants(quick_run):
    run, reports, _ = quick_run
    target = run / "nominal" / "schedule.csv"
    original = target.read_text()
    target.write_text(original.replace("0,", "0,1", 1))
    steps = {s.name: s for s in pipeline_steps(run, DATA, reports, True, 0)}
    fresh, why = freshness(steps["nominal"], run, reports)
    assert not fresh and "corrupt artefact schedule.csv" in why
    outcome = run_pipeline(run, DATA, reports, quick=True, log=lambda msg: None)
    assert outcome["nominal"] == "ran" and outcome["calibrate"] == "reused"
    assert outcome["evaluate"] == "ran" and outcome["report"] == "ran"
    assert target.read_text() == original  # the same deterministic schedule again


def test_failed_step_is_named_and_earlier_artefacts_stay(quick_run, tmp_path):
    run, reports, _ = quick_run
    before = (run / "calibrate" / "posterior.nc").read_bytes()
    calls = []

    def runner(args):
        calls.append(args[0])
        return 1 if args[0] == "sensitivity" else 0

    shutil.rmtree(run / "sensitivity")
    with pytest.raises(NumericalError, match="step 'sensitivity'"):
        run_pipeline(run, DATA, reports, quick=True, runner=runner, log=lambda msg: None)
    assert calls == ["sensitivity"]  # data and calibrate were reused, nothing after ran
    assert (run / "calibrate" / "posterior.nc").read_bytes() == before
    run_pipeline(run, DATA, reports, quick=True, log=lambda msg: None)  # repair for others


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
    assert result["sections"] == 8 and result["tables"] >= 6
    assert result["images"] >= 9 and result["unloaded"] == 0
    assert result["links"] >= 8 and result["broken"] == 0


def test_markdown_report_links_exist(quick_run):
    _, reports, _ = quick_run
    text = (reports / "report.md").read_text()
    links = [part.split(")", 1)[0] for part in text.split("](")[1:]]
    assert len(links) >= 9
    assert all((reports / link).exists() for link in links)


NOTEBOOKS = sorted((REPO / "notebooks").glob("0*.ipynb"))


@pytest.mark.parametrize("notebook", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_top_to_bottom(notebook, tmp_path):
    import jupytext
    import nbformat
    from nbclient import NotebookClient

    paired = jupytext.read(notebook.with_suffix(".py"))
    stored = nbformat.read(notebook, as_version=4)
    assert [c.source for c in paired.cells] == [c.source for c in stored.cells], \
        "notebook and its .py pair differ: run jupytext --sync"
    work = tmp_path / "notebooks"
    work.mkdir()
    (tmp_path / "data").symlink_to(REPO / "data")
    client = NotebookClient(stored, timeout=300, kernel_name="python3",
                            resources={"metadata": {"path": str(work)}})
    client.execute()
    errors = [o for c in stored.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors
    assert any(Path(work).glob("*.png"))
