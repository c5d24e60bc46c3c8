"""The house rules a newcomer relies on, checked: imports point one way, the papers are cited
by their authors, nothing points at documents outside the repository."""

from __future__ import annotations

import ast
import shutil
import subprocess
from pathlib import Path

import pytest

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


#: The robot package's own layers, bottom up. A module may import its own layer and the
#: ones below; services and drivers sit below all of them.
ROBOT_LAYERS = [
    # configuration, logging, notify: used by everything above
    {"robot.settings", "robot.config", "robot.logs", "robot.notify"},
    # the hardware layer: builds the drivers from the configuration
    {"robot.hardware", "robot.wiring"},
    # the simulated world and robot, which stand in for hardware
    {"robot.sim"},
    # what runs on a robot: calibration, checks, the mission, the daemon and its parts
    {"robot.calibrate", "robot.check", "robot.mission", "robot.outputs", "robot.status",
     "robot.daemon", "robot.replay", "robot.maplog", "robot.progress"},
    # the fleet's base station: no robot below it, only the fleet's services
    {"robot.base"},
    # the simulation runner (above the daemon it drives) and the command line
    {"robot.simulate", "robot.fleet_sim"},
    {"robot.cli", "robot.__main__"},
]  # fmt: skip


def _robot_layer(module: str) -> int:
    if module == "robot":  # the package itself: its version, nothing else
        return 0
    for index, layer in enumerate(ROBOT_LAYERS):
        if any(module == name or module.startswith(name + ".") for name in layer):
            return index
    raise AssertionError(f"{module} is in no layer of ROBOT_LAYERS: add it where it belongs")


def test_the_robot_package_imports_only_downward() -> None:
    """The simulator sits beside the hardware layer, below the daemon; the runner that
    drives the daemon against it sits above. So the hardware layer never imports the
    simulator (the CLI builds the emulated robot and hands it down), and the simulated
    world never imports the daemon."""
    wrong = []
    for path in _modules("robot"):
        relative = path.relative_to(ROOT).with_suffix("")
        module = ".".join(p for p in relative.parts if p != "__init__")
        mine = _robot_layer(module)
        for name in _imports(path):
            if name.startswith("robot.") and _robot_layer(name) > mine:
                wrong.append(f"{module} imports {name}")
    assert not wrong, wrong


def test_no_module_above_400_lines_without_a_reason_at_its_top() -> None:
    """A long module says at its top why it is one piece ("Why one module: ...")."""
    long = []
    for package in ("robot", "services", "drivers", "bench", "tests"):
        for path in _modules(package):
            text = path.read_text(encoding="utf-8")
            if text.count("\n") > 400 and "Why one module:" not in text[:3000]:
                long.append(f"{path.relative_to(ROOT)}: {text.count(chr(10))} lines")
    assert not long, long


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
        for needle in (
            "seed 000",
            "seed 001",
            "seed_00",
            "shared/seeds",
            "hardware.md",
            "design.md",
        ):
            if needle in text:
                wrong.append(f"{name}: {needle}")
    assert not wrong, wrong
    references = (ROOT / "docs" / "references.md").read_text(encoding="utf-8")
    assert "Açıkel" in references and "Toda" in references


def test_the_readme_is_short_starts_with_the_two_commands_and_its_links_resolve() -> None:
    import re

    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    lines = readme.splitlines()
    assert len(lines) <= 170, len(lines)
    top = "\n".join(lines[:25])
    assert "make run" in top and "make test" in top
    documents = ["docs/mapping.md", "docs/operations.md", "docs/formats.md", "bench/README.md"]
    for document in documents:
        assert f"]({document})" in readme, document
    for source in ["README.md", *documents, "docs/references.md"]:
        text = (ROOT / source).read_text(encoding="utf-8")
        for target in re.findall(r"\]\(([^)#]+)\)", text):
            if "://" in target:
                continue
            assert (ROOT / source).parent.joinpath(target).resolve().exists(), (source, target)


def test_every_command_is_in_the_readmes_commands_table(
    capsys: pytest.CaptureFixture[str],
) -> None:
    import re

    from robot.cli import main

    with pytest.raises(SystemExit):
        main(["--help"])
    commands = re.findall(r"^    ([a-z]+) ", capsys.readouterr().out, re.M)
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    table = readme.split("## Commands", 1)[1].split("\n## ", 1)[0]
    assert len(commands) >= 9
    missing = [name for name in commands if f"`robotd {name}" not in table]
    assert not missing, missing
