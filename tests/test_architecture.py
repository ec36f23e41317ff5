"""The architecture as docs/architecture.md states it: arrows only go down, no module
reaches into another's private names, the planner core is pure, and no file or function
grows past what one reading can hold."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = (
    "planner",
    "sim",
    "db",
    "ledger",
    "registry",
    "wire",
    "app",
    "sim_client",
    "migrations",
)
PACKAGES = ("planner", "sim", "db", "ledger", "registry", "wire", "app", "sim_client")
WEB = {"fastapi", "starlette", "uvicorn", "httpx", "websockets"}
DATABASE = {"sqlalchemy", "alembic", "psycopg"}

# package -> the project's packages it may import (besides itself)
MAY_IMPORT = {
    "planner": set(),
    "sim": {"planner"},
    "db": set(),
    "ledger": {"db"},
    "registry": {"db", "planner"},
    "wire": {"planner"},
    "app": {"wire", "registry", "ledger", "planner", "sim"},
    "sim_client": {"wire", "sim", "planner"},
}
# third-party libraries a package must not import
MUST_NOT_IMPORT = {
    "planner": WEB | DATABASE | {"pydantic", "tomllib", "pathlib", "traci", "libsumo"},
    "sim": WEB | DATABASE,
    "db": WEB | {"pydantic"},
    "ledger": WEB | {"pydantic"},
    "registry": WEB | {"pydantic"},
    "wire": WEB | DATABASE,
    "app": DATABASE,
    "sim_client": DATABASE,
}
COMPOSITION_ROOT = {
    "app/main.py": {"db"},
    "sim_client/cli.py": {"app"},
    "sim_client/ledger_cli.py": {"ledger", "db"},
}
"""Modules that wire the stores and may import more: the app's factory runs the schema
migrations (``db.schema``) before it opens the ledger and the registry; ``ccc serve``
starts the service itself (``app.logs.serve``, inside that command only: every other
command reaches the service over the wire); ``ccc ledger`` without ``--server`` opens a
ledger's database itself, so that an auditor's verification need not trust the service
it audits."""
MAX_FILE_LINES = 600
MAX_FUNCTION_LINES = 70


def modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def imports(path: Path) -> list[tuple[str, list[str]]]:
    """(module, names) of every absolute import in the file."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    found: list[tuple[str, list[str]]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, []) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.module, [alias.name for alias in node.names]))
    return found


@pytest.mark.parametrize("package", PACKAGES)
def test_arrows_only_go_down(package: str) -> None:
    offenders: dict[str, list[str]] = {}
    for path in modules(package):
        name = str(path.relative_to(ROOT))
        allowed = MAY_IMPORT[package] | {package} | COMPOSITION_ROOT.get(name, set())
        for module, _ in imports(path):
            root = module.split(".")[0]
            project_arrow = root in PROJECT and root not in allowed
            if project_arrow or root in MUST_NOT_IMPORT[package]:
                offenders.setdefault(name, []).append(module)
    assert offenders == {}


def test_the_app_reaches_no_table() -> None:
    """The routes and flows talk to stores through their services and records, never to
    their rows (``*.models``)."""
    offenders = [
        f"{path.relative_to(ROOT)}: {module}"
        for path in modules("app")
        for module, _ in imports(path)
        if module.split(".")[-1] == "models" and module.split(".")[0] in PROJECT
    ]
    assert offenders == []


@pytest.mark.parametrize("package", PACKAGES)
def test_no_module_imports_another_modules_private_names(package: str) -> None:
    offenders = [
        f"{path.relative_to(ROOT)}: {module}.{name}"
        for path in modules(package)
        for module, names in imports(path)
        if module.split(".")[0] in PROJECT
        for name in names
        if name.startswith("_")
    ]
    assert offenders == []


def test_the_planner_core_reads_no_files() -> None:
    offenders = [
        str(path.relative_to(ROOT))
        for path in modules("planner")
        if any(word in path.read_text(encoding="utf-8") for word in ("open(", "__file__"))
    ]
    assert offenders == []


@pytest.mark.parametrize("package", PACKAGES)
def test_files_and_functions_stay_short(package: str) -> None:
    long_files = []
    long_functions = []
    for path in modules(package):
        text = path.read_text(encoding="utf-8")
        name = str(path.relative_to(ROOT))
        if len(text.splitlines()) > MAX_FILE_LINES:
            long_files.append(name)
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                length = (node.end_lineno or node.lineno) - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    long_functions.append(f"{name}:{node.name} ({length} lines)")
    assert long_files == [] and long_functions == []


def test_the_checker_sees_a_forbidden_arrow(tmp_path: Path) -> None:
    """The import scan finds what it looks for."""
    sample = tmp_path / "sample.py"
    sample.write_text("from app.sp import SocialPlanner\nimport sqlalchemy.orm\n")
    assert [m for m, _ in imports(sample)] == ["app.sp", "sqlalchemy.orm"]


DEEPEST = 3
"""The tree's folders nest this deep at most (``app/sp/parameters``); a line indented
further is a description carried over."""


def layout_tree() -> dict[str, set[str]]:
    """The modules docs/architecture.md's tree names, by folder: the tree's first column,
    indented two spaces per level; ``fast, qp`` names two modules on one line."""
    text = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    block = text.split("```\n", 2)[1]
    named: dict[str, set[str]] = {}
    folders: list[str] = []
    for line in block.splitlines():
        indent = len(line) - len(line.lstrip(" "))
        head = line.strip().split("  ")[0]
        if not head or indent % 2 or indent > 2 * DEEPEST:
            continue  # a wrapped description
        folders = folders[: indent // 2]
        parent = "/".join(folders)
        for name in head.split(", "):
            if parent:
                named.setdefault(parent, set()).add(name.rstrip("/"))
        if head.endswith("/"):
            folders.append(head.rstrip("/"))
    return named


def test_the_layout_tree_names_every_module() -> None:
    """Every folder the tree opens lists exactly its modules and subpackages, one line
    each (a folder summarised on one line, such as ``sim_client/sdk/``, opens none; a
    folder of data files, such as ``sim/scenarios/``, is no module)."""
    tree = layout_tree()
    assert set(PACKAGES) <= set(tree)
    for folder, names in tree.items():
        path = ROOT / folder
        actual = {p.stem for p in path.glob("*.py") if p.stem != "__init__"} | {
            p.name for p in path.iterdir() if len(list(p.glob("*.py"))) > 1
        }
        assert names == actual, folder


def test_the_formatter_owns_every_layout() -> None:
    """No line of the project's Python opts out of the formatter (limits are met by
    splitting, never by squeezing)."""
    markers = ("# fmt: " + "skip", "# fmt: " + "off")
    offenders = [
        f"{path.relative_to(ROOT)}:{number}"
        for folder in (*PACKAGES, "tests", "bench", "migrations")
        for path in sorted((ROOT / folder).rglob("*.py"))
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
        if any(marker in line for marker in markers)
    ]
    assert offenders == []
