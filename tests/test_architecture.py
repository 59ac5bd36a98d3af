"""The package's layers, from the bottom: ``core`` (errors, files, settings, progress,
parallel units), ``model`` (equations, parameters, simulation, the measurement equation,
census data), ``inference`` (priors, fits, calibration, posterior draws, sensitivity),
``decisions`` (control, planning, evaluation, operations, updates, closed loop) and
``workflow`` (stages, pipeline, CLI, report, plots). A module imports only from its own
layer and those below, never through a cycle, not even by function-level imports (an import
for annotations alone, under ``if TYPE_CHECKING:``, runs nowhere); within the workflow the
shells (CLI, pipeline) sit on the stages and the report, never the other way. Inside the
inference layer the Laplace refits are one engine's (``inference.refit.Refit``), used
through its public methods.

Beside the package: the tests import no benchmark script (the worlds and judges both use are
``workflow.worlds``), and a benchmark script imports no other script, only the package and
the folder's one helper module, ``benchmarks/_common.py``."""

from __future__ import annotations

import ast
from graphlib import CycleError, TopologicalSorter
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "bsf_robust"
TESTS, BENCHMARKS = PACKAGE.parent / "tests", PACKAGE.parent / "benchmarks"
LAYERS = ("core", "model", "inference", "decisions", "workflow")


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts) or "__init__"


def type_checking_nodes(tree: ast.AST) -> set[int]:
    """The ids of the nodes under ``if TYPE_CHECKING:`` (imports for annotations alone)."""
    return {id(n) for node in ast.walk(tree) if isinstance(node, ast.If) and
            ast.unparse(node.test) in {"TYPE_CHECKING", "typing.TYPE_CHECKING"}
            for statement in node.body for n in ast.walk(statement)}


def imports(function_level: bool, typing: bool = True) -> dict[str, set[str]]:
    """Module (dotted, below bsf_robust) -> the package modules it imports (at module level,
    or anywhere; without ``typing``, not those under ``if TYPE_CHECKING:``), relative or
    absolute (``import bsf_robust.x``, ``from bsf_robust.x import y``); a name imported from
    a package counts as its submodule when it is one."""
    modules = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        package = [] if name == "__init__" else (
            name.split(".") if path.name == "__init__.py" else name.split(".")[:-1])
        tree = ast.parse(path.read_text())
        nodes = ast.walk(tree) if function_level else iter(tree.body)
        typed = set() if typing else type_checking_nodes(tree)
        deps = set()
        for node in nodes:
            if id(node) in typed:
                continue
            targets = []  # (module below bsf_robust, the names imported from it)
            if isinstance(node, ast.ImportFrom) and node.level:
                base = package[:len(package) - node.level + 1]
                targets.append((".".join(base + ([node.module] if node.module else [])),
                                [a.name for a in node.names]))
            elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == \
                    PACKAGE.name:
                targets.append((node.module.partition(".")[2], [a.name for a in node.names]))
            elif isinstance(node, ast.Import):
                targets += [(a.name.partition(".")[2], []) for a in node.names
                            if a.name.split(".")[0] == PACKAGE.name]
            for target, names in targets:
                deps.add(target or "__init__")
                for alias in names:
                    sub = f"{target}.{alias}" if target else alias
                    if sub in modules:
                        deps.add(sub)
                        deps.discard(target or "__init__")
        graph[name] = deps - {name}
    return graph


def layer(module: str) -> int:
    """The layer's rank; the package's root modules (``__init__``, ``__main__``) sit on top."""
    top = module.split(".")[0]
    return LAYERS.index(top) if top in LAYERS else len(LAYERS)


def test_the_layers_are_the_packages():
    assert {p.name for p in PACKAGE.iterdir() if p.is_dir() and p.name != "__pycache__"} == \
        set(LAYERS)
    assert {p.name for p in PACKAGE.glob("*.py")} == {"__init__.py", "__main__.py"}


def test_no_import_cycles():
    for function_level in (False, True):
        try:
            order = list(TopologicalSorter(imports(function_level, typing=False)
                                           ).static_order())
        except CycleError as err:  # pragma: no cover - the message is the point
            raise AssertionError(f"import cycle: {err.args[1]}") from None
        assert order.index("model.equations") < order.index("workflow.stages.optimize") < \
            order.index("workflow.pipeline")


def test_layers_point_one_way():
    graph = imports(function_level=True)
    upward = {(module, dep) for module, deps in graph.items() for dep in deps
              if dep != "__init__" and layer(dep) > layer(module)}
    assert not upward, sorted(upward)
    # The stages' root package re-exports its modules; below it nothing uses the shells.
    shells = {"workflow.cli", "workflow.pipeline"}
    for module, deps in graph.items():
        if module not in {"__main__", "workflow.cli"}:
            assert "workflow.cli" not in deps, module
        if module.startswith("workflow.stages") or module in {"workflow.report",
                                                               "workflow.plots"}:
            assert not deps & shells, (module, deps)
    # The measurement equation knows the model's states only (do-mpc's y = h(x)).
    assert not graph["model.observation"] - {"core.errors", "model.equations",
                                             "core.settings"}


def class_members(path: Path, name: str) -> set[str]:
    """The names a class of a module defines (methods, properties, class attributes)."""
    cls = next(n for n in ast.parse(path.read_text()).body
               if isinstance(n, ast.ClassDef) and n.name == name)
    return {n.name for n in cls.body if isinstance(n, ast.FunctionDef)} | {
        t.id for n in cls.body if isinstance(n, ast.AnnAssign | ast.Assign)
        for t in (n.targets if isinstance(n, ast.Assign) else [n.target])
        if isinstance(t, ast.Name)}


def test_the_refits_are_one_engine_used_by_its_public_methods():
    """Issue 37: the Laplace refits of the design step and of compare (SPEC sections 10-11)
    are :class:`bsf_robust.inference.refit.Refit`'s; the calibration defines none of its
    methods (nothing calls a Laplace step on a Calibration). Outside ``inference/`` no module
    imports the census Op (``inference.census_op``) or a private name of the engine's module,
    or touches a private member of the engine or of the calibration. The inference layer
    prints nothing: the calibration returns its warnings and its caller says them."""
    inference = PACKAGE / "inference"
    engine = class_members(inference / "refit.py", "Refit")
    calibration = class_members(inference / "calibrate.py", "Calibration")
    public = {n for n in engine if not n.startswith("_")}
    assert {"observe", "laplace", "laplace_draws", "corrected", "point_at", "raveled_start",
            "log_density_at", "draws_at", "mode_point"} <= public
    assert not public & calibration, sorted(public & calibration)
    private = {n for n in engine | calibration if n.startswith("_") and not n.endswith("__")}
    graph = imports(function_level=True)
    for path in PACKAGE.rglob("*.py"):
        module = module_name(path)
        if module.startswith("inference"):
            continue
        assert "inference.census_op" not in graph[module], module
        tree = ast.parse(path.read_text())
        # A private name the module defines itself is its own (decisions.control's _build).
        own = {n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").endswith(
                    "inference.refit"):
                assert not [a.name for a in node.names if a.name.startswith("_")], module
            if isinstance(node, ast.Attribute):
                assert node.attr not in private - own, (module, node.attr)
    for path in inference.glob("*.py"):
        calls = [n for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.Call)
                 and isinstance(n.func, ast.Name) and n.func.id == "print"]
        assert not calls, path.name


def absolute_imports(path: Path) -> set[str]:
    """The top-level names of the modules a file imports anywhere, by absolute imports."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and not node.level:
            names.add(node.module.split(".")[0])
    return names


def test_no_test_imports_the_benchmarks():
    importing = sorted(str(p.relative_to(TESTS)) for p in TESTS.rglob("*.py")
                       if BENCHMARKS.name in absolute_imports(p))
    assert not importing, importing


def test_every_interval_takes_its_critical_value_from_one_place():
    """Issue 36 item 9: a mean +- CI was computed in five places with two critical values
    (1.96 in planning and evaluation); every one is now ``core.estimates``' Student's t."""
    home = PACKAGE / "core" / "estimates.py"
    for path in PACKAGE.rglob("*.py"):
        nodes = list(ast.walk(ast.parse(path.read_text())))
        t_quantiles = [ast.unparse(n.func) for n in nodes if isinstance(n, ast.Call)
                       and ast.unparse(n.func).endswith("t.ppf")]
        normal_values = [n.value for n in nodes if isinstance(n, ast.Constant)
                         and n.value in (1.96, 1.645)]
        assert path == home or not t_quantiles + normal_values, path.name


def test_no_benchmark_script_imports_another():
    scripts = {p.stem for p in BENCHMARKS.glob("*.py")} - {"_common"}
    assert len(scripts) > 10
    for path in BENCHMARKS.glob("*.py"):
        assert not absolute_imports(path) & (scripts | {BENCHMARKS.name}), path.name


def test_the_readme_is_what_a_newcomer_reads():
    """Issue 37: the README is at most 300 lines (what it is, quick start, the commands,
    your own data, where to read more); the method and the measured history live in docs/,
    and every local link of the README and docs/ exists."""
    import re

    root = PACKAGE.parent
    readme = root / "README.md"
    assert len(readme.read_text().splitlines()) <= 300
    for page in (readme, *sorted((root / "docs").glob("*.md"))):
        for target in re.findall(r"\]\(([^)#\s]+)", page.read_text()):
            if "://" not in target:
                assert (page.parent / target).exists(), (page.name, target)


def test_one_registry_makes_the_commands_the_pipeline_and_the_report(monkeypatch):
    """Issue 37: every command is a registered stage (:mod:`bsf_robust.workflow.registry`);
    the CLI's subcommands, the pipeline's runner and the report's settings tables are
    derived from it, so a new command is its stage module and one line in MODULES (a toy
    stage registered here is a command at once), and no hand-kept table is left."""
    import sys
    import types

    from bsf_robust.workflow import registry
    from bsf_robust.workflow.cli import _build_parser, main
    from bsf_robust.workflow.pipeline import PipelineSettings, pipeline_steps

    stages = registry.stages()
    subcommands = next(a for a in _build_parser()._actions if a.dest == "command").choices
    # A two-word stage (``season next``) is a command of its group's subcommand.
    assert list(subcommands) == list(dict.fromkeys(name.split()[0] for name in stages))
    for name in (n for n in stages if " " in n):
        family, leaf = name.split()
        nested = next(a for a in subcommands[family]._actions if a.dest == "subcommand")
        assert leaf in nested.choices
    for quick in (True, False):
        for step in pipeline_steps(PipelineSettings(quick=quick)):
            stage = stages[step.stage]
            assert stage.step is not None and stage.artefact.STAGE == step.stage, step.name
            assert isinstance(step.settings, stage.settings), step.name
    workflow = PACKAGE / "workflow"
    assert "COMMANDS" not in (workflow / "cli.py").read_text()
    assert "stages.run_" not in (workflow / "pipeline.py").read_text()
    assert "SETTINGS_OF" not in (workflow / "report.py").read_text()

    said = []
    toy = types.ModuleType("bsf_robust.workflow.stages.toy")
    toy.STAGE = registry.Stage("toy", "a toy", "A toy command.", None,
                               lambda settings, args, say: said.append(args.out))
    monkeypatch.setitem(sys.modules, toy.__name__, toy)
    monkeypatch.setattr(registry, "MODULES", (*registry.MODULES, "stages.toy"))
    registry.stages.cache_clear()
    try:
        assert main(["toy", "--out", "here"]) == 0 and said == ["here"]
    finally:
        registry.stages.cache_clear()
