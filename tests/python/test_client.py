"""The Python client (python-client/, package usm_client) against a real `usmd serve` (issue 5).

Run by tests/run_all.sh. Loopback only, ports chosen here, every wait bounded.
"""

import csv
import itertools
import sys
import json
import pathlib
import subprocess
import tempfile
import time

import numpy as np
import pytest

import usm_client
from usm_client import Client, ClientError, pb
from harness import ROOT, USMD, Server, free_port, paper_case


def scenario(**extra) -> dict:
    return paper_case(1, **extra)


def test_discovery_state_commands_and_control(client):
    sim = client.create(scenario(mode="direct", clock="lockstep"))
    time.sleep(0.3)
    assert sim in client.list_sims()
    assert any(sim.startswith(s) for s in client.list_servers())
    info = client.info(sim)
    assert info.mode == "direct" and info.clock == "lockstep" and info.links == 16
    assert info.state.step == 0 and len(info.state.psi) == 16
    got = []
    sub = client.subscribe_state(sim, got.append)
    time.sleep(0.2)
    client.send_actuation(sim, [2.0, 0.0, 0.0], [0.0] * 15)
    deadline = time.monotonic() + 10
    while not got and time.monotonic() < deadline:
        time.sleep(0.01)
    sub.close()
    assert got and got[0].step == 1 and list(got[0].effector_forces) == [2.0, 0.0, 0.0]
    it = client.states(sim, timeout=10)
    time.sleep(0.3)  # a subscription takes a moment to reach the server
    client.send_effectors(sim, [1.0, 0.5, -0.5])
    s = next(it)
    assert s.step == 2 and list(s.effector_forces) == [1.0, 0.5, -0.5]
    it.close()

    live = client.create(scenario())
    info = client.pause(live)
    stepped = client.step(live, 5)
    assert stepped.step == info.step + 5
    assert client.resume(live).status == pb.SIM_STATUS_RUNNING
    client.delete(live)
    client.delete(sim)


def test_a_zenoh_config_file_such_as_the_lowlatency_one(tmp_path):
    server = Server(tmp_path, ("--zenoh-config", str(ROOT / "server" / "zenoh-lowlatency.example.json5")))
    try:
        config = ROOT / "client-rs" / "zenoh-lowlatency-client.example.json5"
        with Client(connect=[server.zenoh], http=server.http, zenoh_config=config, timeout=5.0) as c:
            assert c.endpoints == [server.zenoh]  # the file's endpoint replaced
            sim = c.create(scenario())
            steps = [s.step for s in itertools.islice(c.states(sim, timeout=10), 5)]
            assert steps == sorted(steps) and len(set(steps)) == 5
            info = c.pause(sim)
            assert c.step(sim, 3).step == info.step + 3
            c.delete(sim)
    finally:
        server.stop(15)
    with pytest.raises(ClientError, match="no-such-file.json5"):
        Client(zenoh_config=tmp_path / "no-such-file.json5")


def test_bad_use_gets_clear_errors(client):
    port = free_port()
    t0 = time.monotonic()
    with pytest.raises(ClientError, match=f"tcp/127.0.0.1:{port}"):
        Client(connect=[f"tcp/127.0.0.1:{port}"])
    assert time.monotonic() - t0 < 15
    with pytest.raises(ClientError, match="nope-1"):
        client.info("nope-1")
    with pytest.raises(ClientError, match="422|400"):
        client.create({"links": 3})
    sim = client.create(scenario(mode="direct", clock="lockstep"))
    events = client.events(sim, timeout=10)
    time.sleep(0.2)
    client.send_effectors(sim, [1.0, 2.0])
    ev = next(events)
    events.close()
    assert ev.kind == pb.EVENT_KIND_COMMAND_REJECTED and "3" in ev.message, ev.message
    # The rejection surfaces as an exception on the client's next call for that simulation.
    deadline = time.monotonic() + 10
    with pytest.raises(ClientError, match="forces"):
        while time.monotonic() < deadline:
            client.check(sim)
            time.sleep(0.02)
    client.check(sim)  # raised once
    with pytest.raises(ClientError, match="running on its clock"):
        client.step(client.create(scenario()), 1)
    with pytest.raises(ValueError):
        client.send_joints(sim, [0.0] * 15, kind="angles")


def test_rust_and_python_decode_a_recording_to_the_same_numbers(tmp_path):
    """`usmd run` writes the CSV (Rust, 17 significant digits) and the MCAP of one run;
    read_recording must give exactly the CSV's numbers at every recorded step."""
    rec, out = tmp_path / "run.mcap", tmp_path / "run.csv"
    subprocess.run([USMD, "run", str(ROOT / "scenarios" / "paper-case-1.json"), "--duration", "5", "--quiet",
                    "--csv", str(out), "--record", str(rec)], check=True, capture_output=True, timeout=120)
    r = usm_client.read_recording(str(rec))
    assert r.sim_id == "run-1" and r.scenario["name"] == "paper-case-1" and not r.truncated
    rows = list(csv.reader(out.open()))
    header, rows = rows[0], np.array(rows[1:], dtype=float)
    assert r.psi.shape[1] == 16 and len(r.step) > 200
    col = {name: i for i, name in enumerate(header)}
    for k, step in enumerate(r.step):
        row = rows[step]
        assert row[col["t"]] == r.t[k]
        assert (row[col["px"]], row[col["py"]]) == tuple(r.p_cm[k])
        assert np.array_equal(row[col["psi_1"]:col["psi_16"] + 1], r.psi[k])
        assert np.array_equal(row[col["dpsi_1"]:col["dpsi_16"] + 1], r.psi_dot[k])
        assert row[col["cross_track"]] == r.cross_track[k]


def test_the_checked_in_protobuf_module_is_current():
    """Fails when proto/ changed without `python python-client/generate_protos.py`."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("gen", ROOT / "python-client" / "generate_protos.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    with tempfile.TemporaryDirectory() as d:
        fresh = pathlib.Path(d) / "usm_pb2.py"
        gen.generate(fresh)
        checked_in = ROOT / "python-client" / "usm_client" / "usm_pb2.py"
        assert fresh.read_text() == checked_in.read_text(), (
            "python-client/usm_client/usm_pb2.py is stale: run `python python-client/generate_protos.py`")


def test_plot_draws_the_papers_figures(tmp_path):
    pytest.importorskip("matplotlib")
    rec = tmp_path / "run.mcap"
    subprocess.run([USMD, "run", str(ROOT / "scenarios" / "paper-case-1.json"), "--duration", "20", "--quiet",
                    "--record", str(rec)], check=True, capture_output=True, timeout=120)
    out = tmp_path / "figs"
    subprocess.run([sys.executable, "-m", "usm_client.plot", str(rec), "--out", str(out)], check=True, timeout=120)
    for name in ["heading.png", "cross_track.png", "path.png", "forces.png"]:
        data = (out / name).read_bytes()
        assert data.startswith(b"\x89PNG") and len(data) > 5000, name


def test_the_rust_client_and_the_python_client_decode_a_recording_alike(tmp_path):
    rec = tmp_path / "run.mcap"
    subprocess.run([USMD, "run", str(ROOT / "scenarios" / "paper-case-3.json"), "--duration", "3", "--quiet",
                    "--record", str(rec)], check=True, capture_output=True, timeout=120)
    usm = pathlib.Path(USMD).with_name("usm")
    out = subprocess.run([str(usm), "dump", str(rec)], check=True, capture_output=True, text=True, timeout=60).stdout
    rust = [json.loads(line) for line in out.splitlines()]
    py = usm_client.read_recording(str(rec))
    assert len(rust) == len(py.step) > 100
    for k, s in enumerate(rust):
        assert s["step"] == py.step[k] and s["time_s"] == py.t[k]
        assert s["p_cm"] == list(py.p_cm[k]) and s["p_cm_dot"] == list(py.p_cm_dot[k])
        assert s["psi"] == list(py.psi[k]) and s["psi_dot"] == list(py.psi_dot[k])
        assert s["effector_forces"] == list(py.effector_forces[k])
        assert s["cross_track"] == py.cross_track[k] and s["heading_ref"] == py.heading_ref[k]


def test_send_wrench_moves_a_wrench_mode_robot(client):
    """Issue 16: send_wrench always raised (the schema's field is mz, not torque)."""
    sim = client.create(scenario(mode="wrench", clock="lockstep"))
    it = client.states(sim, timeout=10)
    time.sleep(0.3)
    last = None
    for _ in range(20):  # lockstep: one command, one step, one state
        client.send_wrench(sim, [20.0, 0.0, 0.0])
        last = next(it)
    it.close()
    client.check(sim)  # no rejection
    assert last.step == 20
    # The forces allocated for the client's wrench (3 effectors, no saturation) give it back,
    # up to how far the body moved in the step since (the state shows the new pose).
    achieved = last.wrench_achieved
    assert abs(achieved.fx - 20.0) < 1.0 and abs(achieved.fy) < 1.0 and abs(achieved.mz) < 1.0, achieved
    assert any(f != 0.0 for f in last.effector_forces)
    assert last.p_cm_dot.x != 0.0 or last.p_cm_dot.y != 0.0
    client.delete(sim)


def test_the_api_token_protects_both_doors_and_the_client_sends_it(tmp_path):
    """Issue 16: REST calls could not send the bearer token, and the Zenoh side was open."""
    server = Server(tmp_path, ("--api-token", "s3cret"))
    try:
        # Without the token there is no Zenoh session with the server at all.
        with pytest.raises(ClientError, match="cannot reach"):
            Client(connect=[server.zenoh], http=server.http, timeout=5.0, api_token="")
        with Client(connect=[server.zenoh], http=server.http, timeout=5.0, api_token="s3cret") as c:
            sim = c.create(scenario())
            time.sleep(0.3)
            assert sim in c.list_sims()
            assert c.pause(sim).status == pb.SIM_STATUS_PAUSED
            c.api_token = None
            with pytest.raises(ClientError, match="401"):
                c.create(scenario())
            c.api_token = "s3cret"
            c.delete(sim)
    finally:
        server.stop(15)


def test_the_zenoh_user_name_is_the_servers():
    text = (ROOT / "proto" / "src" / "keys.rs").read_text()
    assert f'pub const ZENOH_AUTH_USER: &str = "{usm_client.ZENOH_AUTH_USER}";' in text


def test_streams_give_up_after_the_client_timeout_by_default(client):
    """Issue 16: states()/events() waited for ever by default."""
    with Client(connect=client.endpoints, http=client.http, timeout=0.5) as c:
        sim = c.create(scenario(clock="lockstep"))
        t0 = time.monotonic()
        with pytest.raises(ClientError, match="within 0.5 s"):
            next(c.events(sim))
        assert time.monotonic() - t0 < 5
        c.delete(sim)


def test_control_reset_rate_and_event_subscription(client):
    sim = client.create(scenario())
    got = []
    sub = client.subscribe_events(sim, got.append)
    time.sleep(0.3)
    info = client.control(sim, pb.CONTROL_ACTION_PAUSE)
    assert info.status == pb.SIM_STATUS_PAUSED
    assert client.set_real_time_factor(sim, 2.0).real_time_factor == 2.0
    client.step(sim, 10)
    assert client.reset(sim).step == 0
    with pytest.raises(ClientError, match="real_time_factor"):
        client.set_real_time_factor(sim, 1e-300)
    deadline = time.monotonic() + 10
    while len(got) < 3 and time.monotonic() < deadline:
        time.sleep(0.02)
    sub.close()
    kinds = {e.kind for e in got}
    assert {pb.EVENT_KIND_PAUSED, pb.EVENT_KIND_RATE_CHANGED, pb.EVENT_KIND_RESET} <= kinds, got
    client.delete(sim)


def test_every_public_python_client_method_is_called_by_a_test():
    """The public API listed by introspection: a method no test calls fails here."""
    import inspect
    import re

    text = "".join(p.read_text() for p in pathlib.Path(__file__).parent.glob("*.py"))
    text += (ROOT / "examples" / "los_controller.py").read_text()
    names = set()
    for cls in (usm_client.Client, usm_client.MessageStream, usm_client.Subscription):
        names |= {n for n, _ in inspect.getmembers(cls, inspect.isfunction) if not n.startswith("_")}
    names |= {n for n in usm_client.__all__ if inspect.isfunction(getattr(usm_client, n))}
    missing = sorted(n for n in names if not re.search(r"[.\s(]" + n + r"\(", text))
    assert not missing, f"public methods no test calls: {missing}"


def test_the_vocabulary_is_the_servers(server, client):
    """usm_client.vocab is generated from usm-proto; the server's REST keys and the
    protobuf enums say the same."""
    import urllib.request

    from usm_client import vocab

    sim = client.create(scenario())
    with urllib.request.urlopen(f"{server.http}/v1/sims/{sim}", timeout=5) as r:
        keys = json.load(r)["keys"]
    listed = set(keys.values())
    for suffix in vocab.TOPICS:
        assert f"{vocab.SIMS}/{sim}/{suffix}" in listed, (suffix, keys)
    for suffix in (vocab.INFO, vocab.CONTROL):
        assert f"{vocab.SIMS}/{sim}/{suffix}" in listed
    assert set(vocab.COMMANDS.values()) <= set(vocab.TOPICS)
    for value, name in vocab.STATUS_NAMES.items():
        assert pb.SimStatus.Name(value) == "SIM_STATUS_" + name.upper()
    for value, name in vocab.CONTROL_ACTIONS.items():
        assert pb.ControlAction.Name(value).endswith(name.upper()), (value, name)
    info = client.info(sim)
    assert vocab.STATUS_NAMES[info.status] == "running"
    client.delete(sim)
