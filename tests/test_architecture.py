"""The package's structure: runtime code never imports the synthetic-data package, no import cycle,
imports at module level (but optional dependencies), modules and functions of bounded size."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import hcap

PACKAGE = Path(hcap.__file__).parent
# Modules allowed to import hcap.synthetic: the package itself and the command line, whose
# ``simulate``, ``body synth`` and ``demo`` commands run it.
ALLOWED = ("synthetic", "cli")


def _imported_modules(path: Path) -> set[str]:
    """Every module named by an import statement anywhere in the file (module level or inside functions)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the file's package
                parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
                base = parts[: len(parts) - node.level]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            names.add(mod)
            names.update(f"{mod}.{a.name}" for a in node.names)
    return names


def _runtime_modules() -> list[Path]:
    return [p for p in sorted(PACKAGE.rglob("*.py"))
            if p.relative_to(PACKAGE).parts[0] not in ALLOWED]


def test_the_walker_sees_lazy_imports(tmp_path):
    f = PACKAGE / "synthetic" / "demo.py"
    assert "hcap.synthetic.session" in _imported_modules(f)


def test_runtime_never_imports_synthetic_code():
    offenders = {str(p.relative_to(PACKAGE.parent)): sorted(m for m in _imported_modules(p)
                                                           if m == "hcap.synthetic" or m.startswith("hcap.synthetic."))
                 for p in _runtime_modules()}
    offenders = {k: v for k, v in offenders.items() if v}
    assert not offenders, f"runtime modules import synthetic code: {offenders}"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _import_graph() -> dict[str, set[str]]:
    """hcap module -> the hcap modules it imports (lazy imports included; ``from pkg import mod``
    names the module, ``from mod import name`` the module)."""
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        targets = set()
        for m in _imported_modules(path):
            while m and m not in modules:
                m = m.rpartition(".")[0]
            if m and m != name:
                targets.add(m)
        graph[name] = targets
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]; counter[0] += 1; stack.append(root); on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        x = stack.pop(); on.discard(x); comp.append(x)
                        if x == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
            elif w not in index:
                index[w] = low[w] = counter[0]; counter[0] += 1; stack.append(w); on.add(w)
                work.append((w, iter(sorted(graph[w]))))
            elif w in on:
                low[v] = min(low[v], index[w])
    return out


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycle_between_hcap_modules():
    assert _cycles(_import_graph()) == []


def test_configs_are_generated_from_the_defaults():
    script = PACKAGE.parent / "scripts" / "write_configs.py"
    res = subprocess.run([sys.executable, str(script), "--check"], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr


# Code whose imports are checked: the package, the trainer and the exporter.
SOURCE_DIRS = ("hcap", "training", "export")
# Top-level modules imported inside the functions that need them, each for its reason; everything
# else is imported at module level.
LAZY_IMPORTS_ALLOWED = {
    "ray": "optional: the batch extra",
    "sklearn": "optional: the train extra",
    "joblib": "optional: the train extra",
    "threadpoolctl": "optional: scikit-learn's, with the train extra",
    "fast_simplification": "optional: the build extra",
    "bpy": "optional: only inside Blender",
    "mediapipe": "optional: a benchmark peer",
    "dlib": "optional at run time: the landmark model falls back to OpenCV's Haar detector",
    "matplotlib": "pyplot is imported after choosing the Agg backend, so importing hcap never sets it",
}


def _function_level_imports(source: str) -> list[tuple[int, str]]:
    """(line, module) of each import statement inside a function body."""
    found = []

    def visit(node, in_function):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.Import, ast.ImportFrom)) and in_function:
                names = [a.name for a in child.names] if isinstance(child, ast.Import) else [child.module or ""]
                found.extend((child.lineno, "." * getattr(child, "level", 0) + n) for n in names)
            visit(child, in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

    visit(ast.parse(source), False)
    return found


def test_the_import_walker_finds_function_level_imports():
    src = ("import os\n"
           "def f():\n    import json\n    if True:\n        from scipy import sparse\n"
           "class C:\n    def m(self):\n        try:\n            import ray\n        except ImportError:\n            pass\n")
    assert _function_level_imports(src) == [(3, "json"), (5, "scipy"), (9, "ray")]


def test_imports_are_at_module_level_but_optional_dependencies():
    root = PACKAGE.parent
    offenders = [f"{p.relative_to(root)}:{line}: {mod}"
                 for d in SOURCE_DIRS for p in sorted((root / d).rglob("*.py"))
                 for line, mod in _function_level_imports(p.read_text())
                 if mod.split(".")[0] not in LAZY_IMPORTS_ALLOWED]
    assert not offenders, "function-level imports of non-optional modules (hoist them):\n" + "\n".join(offenders)


# Size limits of the house style: a module <= 800 lines (<= 600 in hcap/body/track), a function <= 120.
SIZE_DIRS = ("hcap", "training", "export", "benchmarks", "scripts")
MAX_MODULE_LINES, MAX_TRACK_MODULE_LINES, MAX_FUNCTION_LINES = 800, 600, 120


def _long_functions(source: str, limit: int) -> list[tuple[str, int, int]]:
    """(name, line, length) of each function longer than ``limit`` lines, decorators included."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            start = min([node.lineno] + [d.lineno for d in node.decorator_list])
            if node.end_lineno - start + 1 > limit:
                out.append((node.name, node.lineno, node.end_lineno - start + 1))
    return out


def test_the_size_checker_finds_a_long_function():
    src = "def short():\n    return 1\n\n\ndef long():\n" + "    x = 1\n" * 130
    assert _long_functions(src, MAX_FUNCTION_LINES) == [("long", 5, 131)]


def test_modules_and_functions_are_within_the_size_limits():
    root = PACKAGE.parent
    over = []
    for d in SIZE_DIRS:
        for p in sorted((root / d).rglob("*.py")):
            src, rel = p.read_text(), p.relative_to(root)
            limit = MAX_TRACK_MODULE_LINES if rel.parts[:3] == ("hcap", "body", "track") else MAX_MODULE_LINES
            if len(src.splitlines()) > limit:
                over.append(f"{rel}: {len(src.splitlines())} lines (limit {limit})")
            over += [f"{rel}:{line} {name}(): {n} lines (limit {MAX_FUNCTION_LINES})"
                     for name, line, n in _long_functions(src, MAX_FUNCTION_LINES)]
    assert not over, "\n".join(over)


def _leaf_parsers(parser, path=()):
    """(command path, parser) of each command that runs something (no further subcommands)."""
    subs = [a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction"]
    if not subs:
        return [(path, parser)]
    return [leaf for a in subs for name, p in a.choices.items() for leaf in _leaf_parsers(p, path + (name,))]


def test_every_command_names_a_handler_that_exists():
    from hcap.cli import build_parser, resolve_handler

    leaves = _leaf_parsers(build_parser())
    assert len(leaves) >= 15
    for path, parser in leaves:
        handler = parser.get_default("handler")
        assert handler and handler.startswith("hcap.cli."), (path, handler)
        assert callable(resolve_handler(handler)), (path, handler)


def test_the_parsers_import_no_heavy_module():
    """``hcap --help`` and usage errors build every parser: they must not import the library's heavy parts."""
    code = ("import sys\nfrom hcap.cli import build_parser\nbuild_parser()\n"
            "print(sorted(m for m in ('torch', 'cv2', 'onnxruntime', 'scipy', 'hcap.capture', 'hcap.batch') "
            "if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "[]", res.stdout
