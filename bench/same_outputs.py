"""Are `make run`'s and `robotd replay`'s outputs the same as at another commit?

    python bench/same_outputs.py REV      # REV: a commit, tag or branch (default: HEAD~1)

Checks REV out into a temporary worktree, runs the simulated robot (`robotd sim --no-stream`)
in both trees, replays the older tree's recording in both, and compares every output file
byte for byte. In ``summary.json`` only the wall-clock fields (how long the run took on this
machine, the longest loop stall and where) may differ. Prints a table and a JSON line;
exits 1 if anything differs.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: Measured on the wall clock: they differ between any two runs.
WALL_CLOCK_KEYS = {"wall_time_s", "worst_loop_lag_ms", "worst_loop_lag_where"}
GIT = shutil.which("git") or "git"


def _run(tree: Path, *args: str) -> None:
    subprocess.run(
        [sys.executable, "-m", "robot.cli", *args],
        cwd=tree,
        check=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def _same(a: Path, b: Path) -> bool:
    if a.name == "summary.json":
        left, right = json.loads(a.read_text()), json.loads(b.read_text())
        for key in WALL_CLOCK_KEYS:
            left.pop(key, None)
            right.pop(key, None)
        return bool(left == right)
    return a.read_bytes() == b.read_bytes()


def compare(rev: str) -> dict[str, str]:
    with tempfile.TemporaryDirectory(prefix="robotd-same-") as tmp:
        base = Path(tmp)
        old_tree = base / "old"
        subprocess.run(
            [GIT, "worktree", "add", "--detach", str(old_tree), rev],
            cwd=ROOT,
            check=True,
            capture_output=True,
        )
        try:
            results: dict[str, str] = {}
            for name, tree in (("old", old_tree), ("new", ROOT)):
                _run(tree, "sim", "--no-stream", "--out", str(base / name / "run"))
            recording = next((base / "old" / "run" / "state" / "recordings").glob("*.mcap"))
            for name, tree in (("old", old_tree), ("new", ROOT)):
                _run(tree, "replay", str(recording), "--out", str(base / name / "replay"))
            for kind in ("run", "replay"):
                for old in sorted((base / "old" / kind).glob("*")):
                    if not old.is_file():
                        continue
                    new = base / "new" / kind / old.name
                    results[f"{kind}/{old.name}"] = (
                        "missing" if not new.exists() else "same" if _same(old, new) else "DIFF"
                    )
            return results
        finally:
            subprocess.run(
                [GIT, "worktree", "remove", "--force", str(old_tree)],
                cwd=ROOT,
                check=False,
                capture_output=True,
            )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rev", nargs="?", default="HEAD~1")
    args = parser.parse_args()
    results = compare(args.rev)
    for name, verdict in results.items():
        print(f"{name:32} {verdict}")
    print(json.dumps({"against": args.rev, "files": results}))
    return 0 if all(v == "same" for v in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
