"""Frame differencing and the motion gate's hysteresis."""

from __future__ import annotations

import numpy as np

from drivers.emulated.frames import static_scene
from services.motion import GateState, Image, MotionDetector, MotionGate


def with_person(scene: Image, x: int) -> Image:
    frame = scene.copy()
    frame[60:200, x : x + 40] = (25, 30, 40)  # dark clothes against a mid-grey wall
    return frame


def test_detector_sees_a_moving_figure_and_ignores_sensor_noise() -> None:
    scene = static_scene(320, 240, seed=1)
    detector = MotionDetector()
    assert not detector.detect(scene).moving  # the first frame is the background
    rng = np.random.default_rng(3)
    noisy = np.clip(scene.astype(np.int16) + rng.integers(-6, 7, scene.shape), 0, 255).astype(
        np.uint8
    )
    assert not detector.detect(noisy).moving
    result = detector.detect(with_person(scene, 100))
    assert result.moving
    x, y, w, h = result.boxes[0]
    assert x <= 100 and x + w >= 140 and y <= 60 and y + h >= 200


def test_gate_pauses_after_k_frames_and_resumes_after_t_seconds_of_stillness() -> None:
    scene = static_scene(320, 240, seed=1)
    gate = MotionGate(pause_after_frames=2, resume_after_s=1.0)
    assert gate.state is GateState.UNKNOWN and not gate.allows_measuring
    t = 0.0
    for _ in range(13):  # warm-up: two agreeing frames, then still for a second
        gate.frame(scene, t)
        t += 0.1
    assert gate.state is GateState.OPEN
    assert gate.pauses == []  # warming up is not a motion pause
    gate.frame(with_person(scene, 50), t)
    assert gate.state is GateState.OPEN  # one frame is not enough
    t += 0.1
    gate.frame(with_person(scene, 60), t)
    assert gate.state is GateState.PAUSED and not gate.allows_measuring
    pause_start = t
    for k in range(5):  # the person walks on
        t += 0.1
        gate.frame(with_person(scene, 70 + 10 * k), t)
    for _ in range(9):  # gone; still for 0.9 s
        t += 0.1
        gate.frame(scene, t)
        assert gate.state is GateState.PAUSED
    t += 0.15
    gate.frame(scene, t)
    assert gate.state is GateState.OPEN
    assert len(gate.pauses) == 1
    assert gate.pauses[0][0] == pause_start


def test_person_who_stops_in_view_is_taken_into_the_background_only_when_still() -> None:
    scene = static_scene(320, 240, seed=2)
    gate = MotionGate(pause_after_frames=1, resume_after_s=0.5)
    for k in range(8):
        gate.frame(scene, k * 0.1)
    t = 1.0
    standing = with_person(scene, 120)
    gate.frame(standing, t)
    assert gate.state is GateState.PAUSED
    # The figure stays there: still differs from the old background, so still "moving"...
    for _ in range(3):
        t += 0.1
        gate.frame(standing, t)
    assert gate.state is GateState.PAUSED


def test_camera_failure_gives_unknown_with_a_policy() -> None:
    scene = static_scene()
    gate = MotionGate(camera_timeout_s=1.0, on_unknown="pause")
    for k in range(15):
        gate.frame(scene, k * 0.1)
    assert gate.allows_measuring
    gate.no_frame(1.5)
    assert gate.state is GateState.OPEN  # not yet
    gate.no_frame(2.5)
    assert gate.state is GateState.UNKNOWN and not gate.allows_measuring
    lenient = MotionGate(on_unknown="continue")
    lenient.no_frame(0.0)
    assert lenient.state is GateState.UNKNOWN and lenient.allows_measuring
