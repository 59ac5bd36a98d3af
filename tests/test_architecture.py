"""The module graph: stages depend on the domain modules, the shells (CLI, pipeline) on the
stages, never the other way round; no import cycles, not even through function-level imports."""

from __future__ import annotations

import ast
from graphlib import CycleError, TopologicalSorter
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "bsf_robust"


def imports(function_level: bool) -> dict[str, set[str]]:
    """Module -> the package modules it imports (at module level, or anywhere)."""
    graph = {}
    for path in sorted(PACKAGE.glob("*.py")):
        tree = ast.parse(path.read_text())
        nodes = ast.walk(tree) if function_level else iter(tree.body)
        deps = set()
        for node in nodes:
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                deps.add(node.module.split(".")[0] if node.module else "__init__")
        graph[path.stem] = deps - {path.stem}
    return graph


def test_no_import_cycles():
    for function_level in (False, True):
        try:
            order = list(TopologicalSorter(imports(function_level)).static_order())
        except CycleError as err:  # pragma: no cover - the message is the point
            raise AssertionError(f"import cycle: {err.args[1]}") from None
        assert order.index("model") < order.index("stages") < order.index("pipeline")


def test_layers_point_one_way():
    graph = imports(function_level=True)
    shells = {"cli", "pipeline", "__main__"}
    for module, deps in graph.items():
        if module not in shells:
            assert not deps & {"cli"}, module
        # replan is a stage (update, then the optimize stage): it may call stages.
        if module not in shells | {"report", "stages", "replan"}:
            assert not deps & {"stages", "pipeline", "report"}, (module, deps)
    assert "cli" not in graph["pipeline"]
    assert not graph["observation"] - {"errors", "model", "settings"}
