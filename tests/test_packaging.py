"""The distribution: an sdist that builds a working install, a wheel with nothing in it that
cannot be imported without the test extra."""

from __future__ import annotations

import subprocess
import sys
import sysconfig
import tarfile
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_NOT_SOURCE = (".git", ".venv", "build", "*.egg-info", "__pycache__", ".*_cache", "robotd-out")


def _run(args: list[str], cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    done = subprocess.run(
        args, cwd=cwd, capture_output=True, text=True, timeout=timeout, check=False
    )
    assert done.returncode == 0, (args, done.stdout[-2000:], done.stderr[-3000:])
    return done


def test_the_sdist_installs_a_robotd_that_checks_and_simulates(tmp_path: Path) -> None:
    dist = tmp_path / "dist"
    # No --sdist/--wheel: build makes the sdist, then the wheel from the unpacked sdist, as
    # an installer would, and leaves no build/ directory in the checkout.
    _run([sys.executable, "-m", "build", "--outdir", str(dist), str(ROOT)], tmp_path)
    (sdist,) = dist.glob("robotd-*.tar.gz")
    (wheel,) = dist.glob("robotd-*.whl")
    with tarfile.open(sdist) as archive:
        names = {name.split("/", 1)[1] for name in archive.getnames() if "/" in name}
    for needed in (
        "systemd/robotd.service",
        "systemd/install.sh",
        "systemd/robotd.toml",
        "Makefile",
        "LICENSE",
        "docs/room_cloud_top.png",
        "tests/data/README.md",
        "services/mapping/_bilinear.c",
    ):
        assert needed in names, needed  # fmt: skip
    with zipfile.ZipFile(wheel) as archive:
        modules = [n for n in archive.namelist() if n.endswith(".py")]
        assert "services/mapping/_bilinear.pyi" in archive.namelist()  # mypy for users
    assert not any(n.startswith(("tests/", "bench/")) for n in modules)
    # A clean venv: robotd from the sdist; its dependencies, at the versions this suite runs
    # with, from this environment's site-packages (a path only: its editable robotd is not
    # activated), so that nothing is downloaded twice.
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", str(venv)], tmp_path)
    python = venv / "bin" / "python"
    purelib = _run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], tmp_path).stdout.strip()  # fmt: skip
    Path(purelib, "deps-of-this-suite.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _run([str(python), "-m", "pip", "install", "--quiet", "--no-deps", str(sdist)], tmp_path)
    where = _run([str(python), "-c", "import robot; print(robot.__file__)"], tmp_path).stdout
    assert str(venv) in where, where  # the installed copy, not this checkout
    # Every module of the wheel imports with the install's dependencies alone.
    importable = [m[:-3].replace("/", ".").removesuffix(".__init__") for m in modules]
    _run([str(python), "-c", f"import importlib; [importlib.import_module(n) for n in {importable!r}]"], tmp_path)  # fmt: skip
    robotd = venv / "bin" / "robotd"
    assert _run([str(robotd), "--version"], tmp_path).stdout.startswith("robotd 0.")
    checked = _run([str(robotd), "check"], tmp_path)
    assert "13 OK, 0 FAIL" in checked.stdout, checked.stdout
    _run([str(robotd), "sim", "--short", "--no-stream", "--out", str(tmp_path / "sim")], tmp_path)
    assert (tmp_path / "sim" / "cloud.ply").exists()
