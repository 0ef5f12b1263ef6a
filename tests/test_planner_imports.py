"""The planner's modules import each other without a cycle (issue 12)."""
import ast
from pathlib import Path

PLANNER = Path(__file__).resolve().parents[1] / "planner"


def _graph():
    """Module -> the planner modules it imports, anywhere in its body (a deferred import
    inside a function counts: hiding a cycle there is what this test forbids)."""
    mods = {p.stem for p in PLANNER.glob("*.py")} - {"__init__"}
    graph = {}
    for m in mods:
        deps = set()
        for node in ast.walk(ast.parse((PLANNER / f"{m}.py").read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level == 1:                                  # from .x import y / from . import x
                    names = [node.module] if node.module else [a.name for a in node.names]
                elif node.module and node.module.startswith("microswarm.planner"):
                    rest = node.module.split(".")[2:]
                    names = rest[:1] if rest else [a.name for a in node.names]
                else:
                    continue
            elif isinstance(node, ast.Import):
                names = [a.name.split(".")[2] for a in node.names
                         if a.name.startswith("microswarm.planner.")]
            else:
                continue
            deps |= {n.split(".")[0] for n in names} & mods
        graph[m] = deps - {m}
    return graph


def _cycle(graph):
    """One import cycle as a list of modules, or None (depth-first search)."""
    state, path = {}, []

    def visit(m):
        state[m] = "open"
        path.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == "open":
                return path[path.index(d):] + [d]
            if d not in state and (c := visit(d)):
                return c
        state[m] = "done"
        path.pop()
        return None

    for m in sorted(graph):
        if m not in state and (c := visit(m)):
            return c
    return None


def test_planner_modules_import_without_a_cycle():
    """GIVEN every module of planner/ and its imports of other planner modules, deferred
    ones included
    WHEN the import graph is searched depth first
    THEN there is no cycle, and the model module imports no solver module."""
    graph = _graph()
    assert {"miqp", "miqp_model", "bnb", "nodeqp", "qpdual"} <= graph.keys()
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))
    assert not graph["miqp_model"] & {"miqp", "bnb", "nodeqp", "qpdual"}


def test_cycle_search_finds_the_old_circle():
    """GIVEN the import graph of the planner before issue 12 (miqp -> bnb -> miqp, bnb ->
    bnb_osqp -> miqp), so that a search that never reports a cycle cannot pass
    WHEN it is searched
    THEN the circle through miqp and bnb is reported."""
    old = {"miqp": {"bnb", "errors"}, "bnb": {"miqp", "bnb_osqp", "qpdual"}, "bnb_osqp": {"miqp"},
           "qpdual": set(), "errors": set()}
    c = _cycle(old)
    assert c is not None and c[0] == c[-1] and {"miqp", "bnb"} <= set(c)
