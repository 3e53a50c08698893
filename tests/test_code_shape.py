"""No function in the package is over MAX_LINES lines or takes over MAX_PARAMS parameters
(``self`` / ``cls`` not counted); the only exceptions are the config literals below.

A function's length is its ``def`` line to its last line (docstring and comments included);
nested functions count for themselves and inside the function around them."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "mtgrasp_jax"
MAX_LINES = 80
MAX_PARAMS = 8
# Functions that are one config literal (one assignment per config key), not logic.
CONFIG_LITERALS = {"defaults.py:paper_config"}


def _functions(path: Path):
    """(qualified name, lines, parameters) of every function and method in ``path``."""
    out = []

    def visit(node, prefix):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                a = child.args
                params = [*a.posonlyargs, *a.args, *a.kwonlyargs, a.vararg, a.kwarg]
                params = [p for p in params if p is not None]
                if prefix and params and params[0].arg in ("self", "cls"):
                    params = params[1:]
                out.append((prefix + child.name, child.end_lineno - child.lineno + 1,
                            len(params)))
                visit(child, f"{prefix}{child.name}.")
            elif isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}{child.name}.")
            else:
                visit(child, prefix)

    visit(ast.parse(path.read_text(), str(path)), "")
    return out


def _offenders():
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).as_posix()
        for name, lines, params in _functions(path):
            if f"{rel}:{name}" in CONFIG_LITERALS:
                continue
            if lines > MAX_LINES:
                found.append(f"{rel}:{name}: {lines} lines")
            if params > MAX_PARAMS:
                found.append(f"{rel}:{name}: {params} parameters")
    return found


def test_no_long_functions_or_parameter_lists():
    offenders = _offenders()
    assert not offenders, "over the limits:\n" + "\n".join(offenders)


def test_the_checker_sees_what_it_counts(tmp_path):
    src = ("class A:\n    def m(self, a, b):\n        def inner(*args, **kw):\n"
           "            return 1\n        return inner\n\n"
           "def f(a, b=1, *, c, d=2):\n" + "    x = 1\n" * 90)
    (tmp_path / "m.py").write_text(src)
    got = {n: (lines, params) for n, lines, params in _functions(tmp_path / "m.py")}
    assert got == {"A.m": (4, 2), "A.m.inner": (2, 2), "f": (91, 4)}


def test_the_config_literals_exist():
    """The allow-list names real functions (a renamed one must leave it)."""
    for entry in CONFIG_LITERALS:
        rel, name = entry.split(":")
        assert name in {n for n, _, _ in _functions(PACKAGE / rel)}, entry
