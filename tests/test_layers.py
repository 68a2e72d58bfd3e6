"""The layers import one way (docs/ARCHITECTURE.md's rule, as far as it holds today): hoitg/core
imports neither the service nor the model nor torch; the service never imports torch or the
model. (model/ still reads the service's preprocessing and refinement for training and
evaluation: the architecture issue moves those into core.)"""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


def offenders(folder: str, banned: tuple) -> list:
    bad = []
    for f in sorted((ROOT / folder).rglob("*.py")):
        for m in imports(f):
            if m.split(".")[0] in banned or any(m == b or m.startswith(b + ".") for b in banned):
                bad.append(f"{f.relative_to(ROOT)} imports {m}")
    return bad


def test_core_imports_nothing_above_it():
    assert offenders("hoitg/core", ("torch", "hoitg.service", "hoitg.model")) == []


def test_the_service_never_imports_torch_or_the_model():
    assert offenders("service", ("torch", "hoitg.model")) == []
