"""Recordings read by the standard Python MCAP readers, against a real `usmd serve`.

Run by tests/run_all.sh (it builds usmd and sets USMD_BIN). Loopback only, ports chosen
here, every wait bounded.
"""

import json
import pathlib
import signal
import subprocess
import time

import pytest
from mcap.reader import NonSeekingReader, make_reader
from mcap_protobuf.decoder import DecoderFactory

from harness import ROOT, USMD, Server

def recording_scenario() -> dict:
    s = json.loads((ROOT / "scenarios" / "paper-case-1.json").read_text())
    s["record"] = True
    return s


def only_file(d: pathlib.Path) -> pathlib.Path:
    files = list(d.glob("*.mcap"))
    assert len(files) == 1, files
    return files[0]


def test_after_kill_9_the_non_seeking_reader_gets_all_but_the_last_second(tmp_path):
    server = Server(tmp_path)
    sim = server.create(recording_scenario())
    time.sleep(1.5)
    killed_ns = time.time_ns()
    server.stop(signal.SIGKILL)
    path = only_file(tmp_path)
    last_publish = 0
    states = 0
    with open(path, "rb") as f:
        reader = NonSeekingReader(f, decoder_factories=[DecoderFactory()])
        try:
            for schema, channel, message, proto in reader.iter_decoded_messages(log_time_order=False):
                last_publish = max(last_publish, message.publish_time)
                if channel.topic == f"usm/v1/sims/{sim['id']}/state":
                    states += 1
                    assert len(proto.psi) == 16
                    assert message.log_time == proto.step * 10_000_000
        except Exception as e:  # the file ends where the kill cut it
            assert "EndOfFile" in type(e).__name__ or "end" in str(e).lower(), repr(e)
    assert states > 40
    assert killed_ns - last_publish < 1_000_000_000, (killed_ns - last_publish) / 1e6

    fixed = tmp_path / "fixed.mcap.out"
    subprocess.run([USMD, "recover", str(path), "-o", str(fixed)], check=True, capture_output=True, timeout=60)
    with open(fixed, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 100
        names = {s.name for s in summary.schemas.values()}
        assert {"usm.v1.State", "usm.v1.Event", "foxglove.SceneUpdate", "foxglove.FrameTransforms"} <= names
        # The robot: each of its 16 links an entity with its box, in its own frame (declared
        # once a second), moved by the transforms of every state.
        scene = next(p for _, c, _, p in reader.iter_decoded_messages() if c.topic.endswith("/foxglove/scene"))
        links = [e for e in scene.entities if e.id.startswith("link_")]
        assert len(links) == 16 and all(len(e.cubes) == 1 and e.frame_id == e.id for e in links)
        tf = next(p for _, c, _, p in reader.iter_decoded_messages() if c.topic.endswith("/foxglove/tf"))
        assert {t.child_frame_id for t in tf.transforms} == {e.frame_id for e in links}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert json.loads(meta["usm.scenario"]["json"])["name"] == "paper-case-1"
        assert meta["usm.session"]["format"] == "usm-recording/1"


def test_sigterm_closes_the_file_with_summary_and_index(tmp_path):
    server = Server(tmp_path)
    server.create(recording_scenario())
    time.sleep(1.0)
    assert server.stop(signal.SIGTERM) == 0
    with open(only_file(tmp_path), "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None, "a closed file has a summary section"
        assert summary.chunk_indexes and all(c.compression == "zstd" for c in summary.chunk_indexes)
        events = [p for _, c, _, p in reader.iter_decoded_messages(topics=None) if c.topic.endswith("/events")]
        assert any(e.message.startswith("created") for e in events)


if __name__ == "__main__":
    raise SystemExit(pytest.main([__file__, "-q"]))
