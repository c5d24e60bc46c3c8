"""The house rules a newcomer relies on, checked: imports point one way, the papers are cited
by their authors, nothing points at documents outside the repository."""

from __future__ import annotations

import ast
import shutil
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports, at any depth (lazy imports inside functions too)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
    return found


def _ours(name: str) -> str | None:
    top = name.split(".")[0]
    return top if top in ("robot", "services", "drivers") else None


def test_imports_point_one_way_robot_services_drivers() -> None:
    allowed = {"drivers": {"drivers"}, "services": {"services", "drivers"}}
    wrong = []
    for layer, may in allowed.items():
        for path in _modules(layer):
            for name in _imports(path):
                top = _ours(name)
                if top is not None and top not in may:
                    wrong.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not wrong, wrong


def test_only_the_composition_root_reaches_into_the_simulator() -> None:
    """robot/sim sits above the hardware layer and the daemon (it drives them); below it,
    nothing imports it. The CLI builds the emulated robot and hands it down."""
    wrong = []
    for path in _modules("robot"):
        relative = path.relative_to(ROOT).as_posix()
        if relative.startswith("robot/sim/") or relative == "robot/cli.py":
            continue
        wrong += [f"{relative} imports {n}" for n in _imports(path) if n.startswith("robot.sim")]
    assert not wrong, wrong


def test_the_papers_are_cited_by_their_authors_and_nothing_points_outside() -> None:
    git = shutil.which("git")
    assert git is not None
    tracked = subprocess.run(
        [git, "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    texts = [f for f in tracked if f.endswith((".py", ".md", ".toml", ".service", ".sh"))]
    texts = [f for f in texts if not f.startswith("tests/data/") and f != "tests/test_layout.py"]
    wrong = []
    for name in texts:
        text = (ROOT / name).read_text(encoding="utf-8").lower()
        for needle in ("seed 000", "seed 001", "shared/seeds", "hardware.md", "design.md"):
            if needle in text:
                wrong.append(f"{name}: {needle}")
    assert not wrong, wrong
    references = (ROOT / "docs" / "references.md").read_text(encoding="utf-8")
    assert "Açıkel" in references and "Toda" in references
