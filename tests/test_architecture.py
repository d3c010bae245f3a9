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
