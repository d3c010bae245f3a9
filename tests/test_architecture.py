"""The package's structure: runtime code never imports the synthetic-data package."""

from __future__ import annotations

import ast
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
    import subprocess
    import sys

    script = PACKAGE.parent / "scripts" / "write_configs.py"
    res = subprocess.run([sys.executable, str(script), "--check"], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
