"""The scan matcher's compiled sums (services/mapping/_bilinear.c) against numpy's.

Both compute one Gauss-Newton iteration of Hector's cost on the bilinear map; they may differ
only in the order of their sums, so a match comes out the same whichever ran. A machine with
no C compiler at install runs numpy's (robotd installs without the kernel).
"""

from __future__ import annotations

import math
import shutil
import sysconfig
from pathlib import Path

import numpy as np
import pytest

import services.mapping.interpolation as interpolation
import services.mapping.matcher as matcher
from robot.sim.scanner import SimScanner, urg_angles
from robot.sim.scenarios import scenario
from services.mapping.mapper import Mapper, Scan, compose

kernel = matcher._bilinear  # type: ignore[attr-defined]
needs_kernel = pytest.mark.skipif(kernel is None, reason="no C compiler at install: numpy only")


def _flat(sums: matcher.Sums) -> np.ndarray:
    cost, mean, h, g = sums
    return np.array([cost, mean, *h, *g])


def test_the_kernel_is_built_wherever_a_compiler_and_pythons_headers_are() -> None:
    headers = Path(sysconfig.get_paths()["include"], "Python.h")
    if shutil.which("cc") is None or not headers.exists():
        pytest.skip("no C compiler or no Python.h here: robotd matches with numpy")
    assert kernel is not None, "services/mapping/_bilinear.c was not built at install"


@needs_kernel
@pytest.mark.parametrize("bicubic", [False, True], ids=["bilinear", "bicubic"])
@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_the_kernels_sums_are_numpys_on_random_maps_and_beams(dtype: type, bicubic: bool) -> None:
    """Random maps 4 x 4 to 60 x 60, 0-700 beams, many beyond the map's edge (read as the
    edge), every heading: the same sums to the last few bits, bilinear and bicubic."""
    assert kernel is not None
    compiled = kernel.sums_bicubic if bicubic else kernel.sums
    sample = interpolation.sample_bicubic if bicubic else interpolation.sample
    rng = np.random.default_rng(11)
    for trial in range(300):
        rows, cols = (int(v) for v in rng.integers(4, 60, 2))
        field: np.ndarray = rng.random((rows, cols)).astype(dtype)
        beams = rng.normal(0.0, 30.0, (int(rng.integers(0, 700)), 2))
        c, s = math.cos(trial), math.sin(trial)
        shift_u, shift_v, scale = rng.normal(20, 20), rng.normal(20, 20), rng.uniform(5, 50)
        got = _flat(compiled(field, beams, c, s, shift_u, shift_v, scale))
        want = _flat(matcher._sums_numpy(field, beams, c, s, shift_u, shift_v, scale, sample))
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * max(1.0, np.abs(want).max()))


@needs_kernel
def test_the_kernel_names_what_it_cannot_read() -> None:
    assert kernel is not None
    beams = np.zeros((4, 2))
    with pytest.raises(TypeError, match="field: expected float16, float32 or float64"):
        kernel.sums(np.zeros((4, 4), dtype=np.int32), beams, 1.0, 0.0, 0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="field: expected a 2-D grid"):
        kernel.sums(np.zeros(16, dtype=np.float32), beams, 1.0, 0.0, 0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="at least 4 x 4"):
        kernel.sums_bicubic(np.zeros((3, 8)), beams, 1.0, 0.0, 0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match=r"beams: expected \(N, 2\) float64"):
        kernel.sums(np.zeros((4, 4)), np.zeros((4, 3)), 1.0, 0.0, 0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="contiguous"):
        kernel.sums(np.zeros((4, 8))[:, ::2], beams, 1.0, 0.0, 0.0, 0.0, 1.0)


@needs_kernel
def test_a_scan_maps_to_the_same_pose_with_the_kernel_and_with_numpy(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Thirty scans of the simulated room driven along a line, each matched with odometry
    and a heading search, through both: the same poses."""
    pose = (1.6, 1.2, math.radians(15.0))
    scanner = SimScanner(scenario("room", 0).world, pose, 0.8, seed=2)
    angles = urg_angles()
    scans = []
    for k in range(30):
        scanner.pose = compose(pose, (0.02 * k, 0.0, math.radians(0.3 * k)))
        scans.append(Scan(scanner.scan_mm(k / 10) / 1000.0, angles, k / 10))
    step = (0.02, 0.0, math.radians(0.3))

    def poses() -> np.ndarray:
        mapper = Mapper(start=pose, settle_scans=3)
        return np.array(
            [mapper.add(scan, None if k == 0 else step) for k, scan in enumerate(scans)]
        )

    compiled = poses()
    monkeypatch.setattr(matcher, "_bilinear", None)
    np.testing.assert_allclose(poses(), compiled, rtol=0, atol=1e-9)
    moved = np.hypot(*(compiled[-1, :2] - compiled[0, :2]))
    assert 0.5 < moved < 0.65  # it did map the drive (0.58 m)


def test_the_daemon_says_when_the_matcher_runs_in_numpy(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """An operator on a Pi that had no compiler at install sees why mapping is slow."""
    import logging

    from services.mapping.live import LiveMapping
    from services.workers import DeviceWorker

    with caplog.at_level(logging.WARNING, logger="robotd.daemon"):
        LiveMapping(DeviceWorker("mapping", inline=True), (0.0, 0.0))
        assert "numpy" not in caplog.text or kernel is None
        monkeypatch.setattr(matcher, "_bilinear", None)
        LiveMapping(DeviceWorker("mapping", inline=True), (0.0, 0.0))
    assert "the scan matcher runs in numpy" in caplog.text
    assert "build-essential python3-dev" in caplog.text
