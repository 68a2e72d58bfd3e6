"""The layers import one way (docs/ARCHITECTURE.md): hoitg/core imports neither the service, the
model nor torch; model/ never imports the service; the service never imports torch or the model.
And one place for each job: one onnxruntime session factory, one reader of torch files, the
preprocessing values written down once (in core's Preprocessing, read from the bundle), no CLI
function over 120 lines; no import cycle among the project's modules (in-function imports too); no
new function over 80 lines."""
import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ("hoitg", "model", "service")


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


def package_files():
    for folder in PACKAGE:
        yield from sorted((ROOT / folder).rglob("*.py"))


def test_core_imports_nothing_above_it():
    assert offenders("hoitg/core", ("torch", "hoitg.service", "hoitg.model")) == []


def test_the_model_never_imports_the_service():
    assert offenders("model", ("hoitg.service",)) == []


def test_the_service_never_imports_torch_or_the_model():
    assert offenders("service", ("torch", "hoitg.model")) == []


def test_the_walk_sees_a_wrong_arrow(tmp_path):
    # the checker itself: a file that imports the service from the model side is caught
    (tmp_path / "m.py").write_text("from hoitg.service.app import create_app\nimport torch.nn\n")
    assert imports(tmp_path / "m.py") == {"hoitg.service.app", "torch.nn"}


def calls(pattern: str) -> list[str]:
    rx = re.compile(pattern)
    return [f"{f.relative_to(ROOT)}:{i + 1}" for f in package_files()
            for i, line in enumerate(f.read_text().splitlines()) if rx.search(line) and not line.lstrip().startswith("#")]


def test_one_session_factory_and_one_torch_file_reader():
    assert [c.split(":")[0] for c in calls(r"InferenceSession\(")] == ["hoitg/core/runtime/onnx_session.py"]
    assert [c.split(":")[0] for c in calls(r"torch\.load\(")] == ["model/checkpoint.py"]


def test_no_preprocessing_constant_in_the_service():
    # the crop's size, its box expansion and the mask threshold come from the bundle
    # (Bundle.preprocessing); core writes the defaults down once, in hoitg/core/bundle/bundle.py
    number = re.compile(r"(?<![\w.])(512|256|1\.3|128)(?![\w.])")
    about = re.compile(r"crop|mask|expan|threshold|input_px", re.I)
    named = re.compile(r"CROP_PX|BOX_EXPANSION|MASK_THRESHOLD|INPUT_PX")
    bad = []
    for folder in ("service", "hoitg/core"):
        for f in sorted((ROOT / folder).rglob("*.py")):
            if f.name == "bundle.py":
                continue
            for i, line in enumerate(f.read_text().splitlines()):
                code = line.split("#")[0]
                if named.search(code) or (number.search(code) and about.search(code) and '"""' not in code):
                    bad.append(f"{f.relative_to(ROOT)}:{i + 1}: {line.strip()}")
    assert bad == []


def test_no_cli_function_over_120_lines():
    tree = ast.parse((ROOT / "hoitg" / "cli.py").read_text())
    long = [(n.name, n.end_lineno - n.lineno + 1) for n in ast.walk(tree)
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > 120]
    assert long == []
    # and every command declares its flags in its own module
    from hoitg.cli import COMMANDS, build_parser

    assert len({c.name for c in COMMANDS}) == len(COMMANDS) >= 17
    ap = build_parser(every=True)
    sub = next(a for a in ap._actions if a.dest == "command")
    assert sorted(sub.choices) == sorted(c.name for c in COMMANDS)
    for name, p in sub.choices.items():
        assert any(a.option_strings for a in p._actions if a.dest != "help"), name


def module_name(path: Path) -> str:
    """A file's import name: hoitg/core/x.py -> hoitg.core.x; model/ and service/ are hoitg.model, hoitg.service."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[0] in ("model", "service"):
        parts = ["hoitg"] + parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict:
    """module -> the project's modules it imports, at module level and inside functions alike
    (``from a import b`` counts ``a`` and, where ``a.b`` is a module, ``a.b``)."""
    mods = {module_name(f): f for f in package_files()}
    graph = {}
    for m, f in mods.items():
        found = set()
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
        graph[m] = {n for n in found if n in mods and n != m}
    return graph


def cycles(graph: dict) -> list:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle_among_the_projects_modules():
    graph = import_graph()
    assert len(graph) > 60 and "hoitg.core.common.work_grid" in graph["hoitg.core.fit.refine"]
    assert cycles(graph) == []


def test_the_cycle_check_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


# No function over 80 lines (issue #28; the last seven were split in session 13).
LONG_FUNCTIONS: dict = {}


def test_no_new_function_over_80_lines():
    long = {}
    for f in package_files():
        for n in ast.walk(ast.parse(f.read_text())):
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > 80:
                long[f"{f.relative_to(ROOT).as_posix()}:{n.name}"] = n.end_lineno - n.lineno + 1
    grown = {k: v for k, v in long.items() if v > LONG_FUNCTIONS.get(k, 80)}
    assert grown == {}, "functions over 80 lines (split them): " + ", ".join(f"{k} ({v})" for k, v in grown.items())
