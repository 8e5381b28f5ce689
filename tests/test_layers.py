"""The package's layers, read from its source (ast, nothing imported).

Each subpackage is a layer that imports only from the layers below it
(docs/architecture.md): an upward import, an import circle between modules,
or a private name imported from another module fails here. Imports under
``if TYPE_CHECKING:`` and inside functions count like any other. So does a
module over MAX_MODULE_LINES lines or a function over MAX_FUNCTION_LINES
(its docstring and decorators included).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "qftsynth"

# lowest first; a module may import from its own layer and the ones before it
LAYERS = ("base", "lti", "model", "qft", "analysis", "synthesis", "io", "shape", "top")
# the package's top-level modules: the foundations, and the entry points above all
BASE = {"errors", "threads", "mpl"}
TOP = {"", "cli", "__main__"}  # "" is qftsynth/__init__.py
MAX_MODULE_LINES = 1200
MAX_FUNCTION_LINES = 150


def module_name(path: Path, root: Path = PACKAGE) -> str:
    """Dotted name inside the package ('' for the package itself)."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def layer_of(module: str) -> str:
    """The layer a module belongs to (its subpackage, or base / top)."""
    head = module.split(".")[0]
    if "." in module or head in LAYERS:
        return head
    if head in BASE:
        return "base"
    if head in TOP:
        return "top"
    raise AssertionError(f"qftsynth.{module} belongs to no layer: add it to BASE or TOP, "
                         "or move it into a subpackage")


def imports_of(path: Path, root: Path = PACKAGE) -> list[tuple[str, str, int]]:
    """(imported module, imported name or '', line) for every import of the package
    itself in ``path``; a name that is a module of the package counts as that module."""
    modules = {module_name(p, root) for p in root.rglob("*.py")}
    here = module_name(path, root)
    package = here.split(".") if path.name == "__init__.py" else here.split(".")[:-1]
    if here == "":
        package = []
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level == 0:
                if not (node.module == root.name or
                        (node.module or "").startswith(root.name + ".")):
                    continue
                base = (node.module or "").split(".")[1:]
            else:
                up = node.level - 1
                base = package[: len(package) - up] if up else list(package)
                base += (node.module or "").split(".") if node.module else []
            target = ".".join(p for p in base if p)
            for alias in node.names:
                sub = ".".join(p for p in (*base, alias.name) if p)
                if sub in modules:
                    out.append((sub, "", node.lineno))
                else:
                    out.append((target, alias.name, node.lineno))
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == root.name or alias.name.startswith(root.name + "."):
                    out.append((alias.name.partition(".")[2], "", node.lineno))
    return out


def graph(root: Path = PACKAGE) -> dict[str, set[str]]:
    """Module -> the package's modules it imports."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        me = module_name(path, root)
        out[me] = {m for m, _, _ in imports_of(path, root) if m != me}
    return out


def circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), and the
    modules that import themselves."""
    index, low, stack, on, found = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in edges:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def upward_imports(root: Path = PACKAGE) -> list[str]:
    out = []
    for path in sorted(root.rglob("*.py")):
        me = module_name(path, root)
        mine = LAYERS.index(layer_of(me))
        for target, _, line in imports_of(path, root):
            if target.split(".")[0] in TOP and target != "":
                continue
            theirs = LAYERS.index(layer_of(target)) if target else len(LAYERS) - 1
            if theirs > mine:
                out.append(f"{path.relative_to(root.parent)}:{line}: qftsynth.{me} "
                           f"({LAYERS[mine]}) imports qftsynth.{target} ({LAYERS[theirs]})")
    return out


def private_imports(root: Path = PACKAGE) -> list[str]:
    out = []
    for path in sorted(root.rglob("*.py")):
        me = module_name(path, root)
        for target, name, line in imports_of(path, root):
            private_name = name.startswith("_") and not name.startswith("__")
            private_module = any(p.startswith("_") and not p.startswith("__")
                                 for p in target.split(".") if p)
            if target != me and (private_name or private_module):
                out.append(f"{path.relative_to(root.parent)}:{line}: "
                           f"{name or target} from qftsynth.{target}")
    return out


def test_every_module_has_a_layer():
    for path in PACKAGE.rglob("*.py"):
        layer_of(module_name(path))


def test_no_upward_import():
    assert upward_imports() == []


def test_no_import_circle():
    assert circles(graph()) == []


def test_no_private_name_from_another_module():
    assert private_imports() == []


def oversized(root: Path = PACKAGE) -> list[str]:
    """Modules over MAX_MODULE_LINES lines and functions (methods and nested ones
    too) over MAX_FUNCTION_LINES, decorators and docstring included."""
    out = []
    for path in sorted(root.rglob("*.py")):
        text = path.read_text()
        where = path.relative_to(root.parent)
        if len(text.splitlines()) > MAX_MODULE_LINES:
            out.append(f"{where}: {len(text.splitlines())} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                first = min([node.lineno] + [d.lineno for d in node.decorator_list])
                n = node.end_lineno - first + 1
                if n > MAX_FUNCTION_LINES:
                    out.append(f"{where}:{node.lineno}: {node.name}, {n} lines")
    return out


def test_no_module_or_function_too_long():
    assert oversized() == []


# the checks themselves, on a small package written here: each must catch its case

def _write(root: Path, files: dict[str, str]) -> Path:
    pkg = root / "qftsynth"
    for name, text in files.items():
        p = pkg / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return pkg


@pytest.fixture()
def toy(tmp_path):
    return _write(tmp_path, {
        "__init__.py": "from .synthesis.run import go\n",
        "errors.py": "",
        "lti/__init__.py": "", "lti/tf.py": "def _helper():\n    pass\n",
        "model/__init__.py": "", "model/plant.py": "from ..lti.tf import _helper\n",
        "analysis/__init__.py": "",
        "analysis/check.py": "def f():\n    from ..synthesis.run import go\n",
        "synthesis/__init__.py": "",
        "synthesis/run.py": "from ..analysis import check\nfrom . import loop\ndef go():\n"
                            "    pass\n",
        "synthesis/loop.py": "from .run import go\n",
    })


def test_the_checks_catch_what_they_are_for(toy):
    ups = upward_imports(toy)
    assert len(ups) == 1 and "qftsynth.analysis.check (analysis) imports " \
        "qftsynth.synthesis.run (synthesis)" in ups[0]
    cyc = circles(graph(toy))
    assert sorted(map(tuple, cyc)) == [("analysis.check", "synthesis.run"),
                                       ("synthesis.loop", "synthesis.run")] or \
        sorted(map(tuple, cyc)) == [("analysis.check", "synthesis.loop", "synthesis.run")]
    priv = private_imports(toy)
    assert len(priv) == 1 and "_helper from qftsynth.lti.tf" in priv[0]


def test_the_size_check_catches_a_long_function(tmp_path):
    body = "".join(f"    x{i} = {i}\n" for i in range(MAX_FUNCTION_LINES))
    pkg = _write(tmp_path, {"__init__.py": "", "lti/__init__.py": "",
                            "lti/tf.py": f"@staticmethod\ndef long():\n{body}\n\n"
                                         f"def short():\n    pass\n"})
    found = oversized(pkg)
    assert len(found) == 1 and "long, 152 lines" in found[0]


def test_a_clean_toy_passes(tmp_path):
    pkg = _write(tmp_path, {
        "__init__.py": "from .analysis.check import f\n",
        "lti/__init__.py": "", "lti/tf.py": "def helper():\n    pass\n",
        "analysis/__init__.py": "",
        "analysis/check.py": "from ..lti.tf import helper\nfrom ..lti import tf\n"
                             "def f():\n    return helper, tf\n",
    })
    assert upward_imports(pkg) == [] and circles(graph(pkg)) == [] and \
        private_imports(pkg) == []
