"""robotd read by tools nobody on this project wrote: Foxglove's own TypeScript libraries.

``@foxglove/ws-protocol``'s ``FoxgloveClient`` subscribes to every channel of a running
robotd and decodes each message with the schema its channel advertises;
``@mcap/core``'s ``McapIndexedReader`` reads a recording by its indexes, as Foxglove does to
seek. Both run under node (``tests/node/``, installed by ``make test`` with ``npm ci``).
"""

from __future__ import annotations

import json
import subprocess
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from robot.config import load_config
from robot.simulate import SIM_EPOCH_NS, run_sim
from services.recording import read_recording
from tests.helpers import ROOT, robotd, run_config
from tests.helpers import node_check as _node

#: One worker runs this module, so the yard run below is made once, not once per worker.
pytestmark = pytest.mark.xdist_group("interop")


@pytest.fixture(scope="module")
def yard(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any]:
    """One simulated run that records every topic: the yard (a GPS anchor, steps that see
    only sky) with a URG on board. Returns its output directory and its daemon."""
    import dataclasses

    base = load_config(None)
    with_urg = dataclasses.replace(base, urg=dataclasses.replace(base.urg, enabled=True))
    out = tmp_path_factory.mktemp("yard")
    daemons: list[Any] = []
    run_sim(with_urg, "yard", out_dir=out, short=True, stream=False, on_daemon=daemons.append)
    return out, daemons[0]


def test_mcap_indexed_reader_reads_every_message_of_a_recording_by_index(
    yard: tuple[Path, Any],
) -> None:
    (recording,) = sorted((yard[0] / "state" / "recordings").glob("*.mcap"))
    ours = read_recording(recording)
    theirs = _node("mcap_indexed.mjs", str(recording))
    assert theirs["messages"] == len(ours.messages) > 5_000
    assert theirs["topics"] == dict(Counter(m.topic for m in ours.messages))
    # A chunk a (simulated) second, each with its message index; time never goes back.
    assert theirs["chunks"] > 100
    assert theirs["logTimeDecreases"] == 0
    # Epoch time: the simulator's clock starts at its fixed epoch (runs stay bit-identical).
    assert int(theirs["firstLogTimeNs"]) == SIM_EPOCH_NS


def test_foxglove_client_decodes_every_channel_of_a_running_robotd(tmp_path: Path) -> None:
    config = run_config(
        tmp_path,
        "[sweep]\npan_from_deg = -40\npan_to_deg = 40\npan_step_deg = 5\n"
        "tilt_from_deg = 0\ntilt_to_deg = 10\ntilt_step_deg = 5\nsamples = 3\n"
        "[stream]\nport = 0\n",
    )
    process = subprocess.Popen(
        robotd(config, "--log-format", "plain", "run", "--out", str(tmp_path / "out")),
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert process.stderr is not None
        port = None
        for line in process.stderr:  # bounded by pytest-timeout if it never says
            if "stream listening" in line:
                port = int(line.rsplit("port=", 1)[1].split()[0])
                break
        assert port is not None
        seen = _node("ws_view.mjs", str(port), "5")
    finally:
        process.terminate()
        process.wait(timeout=10)
    assert seen["errors"] == []
    topics = seen["topics"]
    for topic in (
        "/robotd/points",
        "/robotd/cloud",
        "/robotd/pose",
        "/tf",
        "/robotd/camera",
        "/robotd/status",
        "/robotd/log",
    ):
        assert topics[topic]["count"] > 0, (topic, topics[topic])
    assert topics["/robotd/status"]["schema"] == "robotd.Status"
    # The whole cloud so far, not only the latest batch: a 3D panel shows the sweep whole.
    assert topics["/robotd/cloud"]["maxPoints"] > topics["/robotd/points"]["maxPoints"]
    for topic, got in topics.items():
        if not got["count"]:
            continue  # no GPS fix indoors
        # One time base: the message's log time and its own timestamp are Unix epoch time,
        # within a second of this machine's clock when it arrived.
        log_ns, received_ns = int(got["logTimeNs"]), int(got["receivedNs"])
        assert abs(received_ns - log_ns) < 1_000_000_000, (topic, got)
        if "timestampNs" in got:
            assert abs(int(got["timestampNs"]) - log_ns) < 1_000_000_000, (topic, got)


def test_every_recorded_message_matches_its_topics_json_schema(yard: tuple[Path, Any]) -> None:
    """Every message of the yard run checked by a JSON-schema validator against the schema
    its file declares for its topic."""
    from jsonschema import Draft202012Validator
    from mcap.reader import make_reader

    seen: Counter[str] = Counter()
    for recording in sorted((yard[0] / "state" / "recordings").glob("*.mcap")):
        with recording.open("rb") as stream:
            reader = make_reader(stream)
            validators: dict[int, Draft202012Validator] = {}
            for schema, channel, message in reader.iter_messages():
                assert schema is not None and schema.encoding == "jsonschema"
                if channel.id not in validators:
                    declared = json.loads(schema.data)
                    Draft202012Validator.check_schema(declared)
                    validators[channel.id] = Draft202012Validator(declared)
                errors = list(validators[channel.id].iter_errors(json.loads(message.data)))
                assert not errors, (channel.topic, [e.message for e in errors[:3]])
                seen[channel.topic] += 1
    expected = {"/robotd/config", "/raw/lidar", "/raw/servo", "/raw/wheels", "/raw/compass",
                "/raw/nmea", "/raw/urg", "/raw/motion", "/raw/camera", "/sweep/step",
                "/sweep/emit", "/mission/station", "/gps/anchor"}  # fmt: skip
    assert set(seen) == expected, set(seen) ^ expected


def test_the_camera_topic_uses_foxgloves_own_schema_exactly() -> None:
    from services.schemas import SCHEMAS

    assert _node("foxglove_schema.mjs", "CompressedImage") == SCHEMAS["/raw/camera"]


def test_the_status_message_matches_its_advertised_schema(yard: tuple[Path, Any]) -> None:
    from jsonschema import validate

    from services.schemas import STATUS_SCHEMA

    validate(yard[1].status(), STATUS_SCHEMA)


def test_the_foxglove_layout_shows_only_topics_robotd_streams() -> None:
    """docs/foxglove-layout.json: every panel in the layout tree is configured, and every
    topic it names is a channel the live stream opens."""
    import re

    layout = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())
    streamed = set(
        re.findall(r'Channel\("(/[a-z_/]+)"', (ROOT / "services" / "stream.py").read_text())
    )
    named = set(re.findall(r'"(/robotd/[a-z_]+|/tf)"', json.dumps(layout["configById"])))
    assert named and named <= streamed, named - streamed

    def panels(node: Any) -> list[str]:
        return [node] if isinstance(node, str) else panels(node["first"]) + panels(node["second"])

    assert sorted(panels(layout["layout"])) == sorted(layout["configById"])
