"""The layout's two rules, kept by the code itself: imports point down only, and no room is
too big to know what one may touch (no class over 300 lines, no function body over 80, no
module over 900, in ``protocols``, ``fakes`` and ``twip_hil``)."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("protocols", "fakes", "twip_hil")

# Lower imports nothing higher. Within twip_hil: the shared leaves, the pure laws, the log,
# the host, what runs the host (sim, sweep), and the faces (CLI, public API, testing).
LAYERS = {
    "protocols": 0,
    "fakes": 1,
    "twip_hil.errors": 2,
    "twip_hil.files": 3,
    "twip_hil.clock": 3,
    "twip_hil.budget": 3,
    "twip_hil.plot": 3,
    "twip_hil.control": 4,
    "twip_hil.record": 5,
    "twip_hil.host": 6,
    "twip_hil.sim": 7,
    "twip_hil.campaign": 7,
    "twip_hil.testing": 8,
    "twip_hil.cli": 8,
    "twip_hil.__main__": 9,
    "twip_hil.model": 8,
    "twip_hil.controller": 8,
    "twip_hil": 8,  # the package's face: lazy re-exports
}
# Only the assembly of the emulated robot builds the fakes; the CLI shows their fault grammar.
MAY_IMPORT_FAKES = {"twip_hil.host.emulated", "twip_hil.cli"}

MAX_CLASS_LINES, MAX_FUNCTION_LINES, MAX_MODULE_LINES = 300, 80, 900


def _modules() -> list[tuple[str, Path]]:
    found = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found.append((".".join(parts), path))
    return found


def _layer(module: str) -> int | None:
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        if ".".join(parts[:n]) in LAYERS:
            return LAYERS[".".join(parts[:n])]
    return None


def _imported(tree: ast.AST) -> set[str]:
    """Every module named by an import, ``from twip_hil import files`` as ``twip_hil.files``;
    imports only for type checking count too, as they are what one reads."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:
                full = f"{node.module}.{alias.name}"
                names.add(full if _layer(full) != _layer(node.module) else node.module)
    # the bare root is imported by any of its submodules' imports anyway (``__version__``)
    return {n for n in names if n.split(".")[0] in PACKAGES and n != "twip_hil"}


def test_imports_point_down():
    upward = []
    for module, path in _modules():
        own = _layer(module)
        for target in _imported(ast.parse(path.read_text())):
            if target.startswith("fakes") and not module.startswith("fakes"):
                if module not in MAY_IMPORT_FAKES:
                    upward.append(f"{module} -> {target} (only the emulated robot builds fakes)")
                continue
            if target.split(".")[0] == module.split(".")[0] == "twip_hil" and (
                target.split(".")[:2] == module.split(".")[:2]
            ):
                continue  # within one room
            if (layer := _layer(target)) is not None and own is not None and layer > own:
                upward.append(f"{module} -> {target}")
    assert upward == []


def _too_big(path: Path) -> list[str]:
    text = path.read_text()
    where = path.relative_to(ROOT)
    found = []
    if (lines := len(text.splitlines())) > MAX_MODULE_LINES:
        found.append(f"{where}: {lines} lines")
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.ClassDef):
            lines, limit, what = node.end_lineno - node.lineno + 1, MAX_CLASS_LINES, "class "
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            # the body, from its first statement: a typer command's option signature not counted
            lines, limit, what = node.end_lineno - node.body[0].lineno + 1, MAX_FUNCTION_LINES, ""
        else:
            continue
        if lines > limit:
            found.append(f"{where}: {what}{node.name} {lines} lines")
    return found


@pytest.mark.parametrize("package", PACKAGES)
def test_no_room_too_big(package):
    assert [
        big for m, path in _modules() if m.split(".")[0] == package for big in _too_big(path)
    ] == []
