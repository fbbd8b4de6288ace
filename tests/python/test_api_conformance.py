"""Issue 16: Schemathesis against a running usmd.

Every operation of `/v1/openapi.json`, all of Schemathesis's checks (server errors, status
codes, content types, headers and bodies against the document, schema-valid data accepted
and schema-invalid data refused, the bearer token, use after delete, links between
operations in its stateful phase), with a response-time bound. Then: no panic in usmd's log,
the demo simulations still stepping at their rate, and a clean exit on SIGTERM.

`USM_SCHEMATHESIS_EXAMPLES` (default 40) and `USM_SCHEMATHESIS_SEED` (default fixed, so that
CI is reproducible; `random` for a new one each run) make longer or varied runs:
`USM_SCHEMATHESIS_EXAMPLES=500 USM_SCHEMATHESIS_SEED=random pytest tests/python/test_api_conformance.py`.
"""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time
import urllib.request

from harness import USMD, free_port

HERE = pathlib.Path(__file__).resolve().parent / "conformance"
TOKEN = "conformance-token"


def get(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=10) as r:
        return json.load(r)


def steps_per_second(http: str, ids: list[str], seconds: float = 2.0) -> dict[str, float]:
    before = {i: get(f"{http}/v1/sims/{i}")["step"] for i in ids}
    t0 = time.monotonic()
    time.sleep(seconds)
    after = {i: get(f"{http}/v1/sims/{i}")["step"] for i in ids}
    dt = time.monotonic() - t0
    return {i: (after[i] - before[i]) / dt for i in ids}


def test_schemathesis_finds_no_server_error_and_no_nonconformance(tmp_path):
    http = f"http://127.0.0.1:{free_port()}"
    zenoh = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "usmd.log"
    with open(log, "w") as err:
        proc = subprocess.Popen(
            [USMD, "serve", "--demo", "--http", http.removeprefix("http://"), "--zenoh-listen", zenoh,
             "--record-dir", str(tmp_path / "rec"), "--api-token", TOKEN],
            stdout=subprocess.PIPE, stderr=err, env={**os.environ, "RUST_LOG": "warn"}, text=True,
        )
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not proc.stdout.readline().startswith("usmd serving"):
            pass
        demos = [s for s in get(f"{http}/v1/sims")["sims"]]
        assert len(demos) >= 4, demos
        ids = [s["id"] for s in demos]

        seed = os.environ.get("USM_SCHEMATHESIS_SEED", "20261217")
        st = pathlib.Path(sys.executable).with_name("st")
        cmd = [str(st), "--config-file", str(HERE / "schemathesis.toml"), "run", f"{http}/v1/openapi.json",
               "--checks", "all", "--max-examples", os.environ.get("USM_SCHEMATHESIS_EXAMPLES", "40"),
               "--workers", "1", "--max-response-time", "10", "-H", f"Authorization: Bearer {TOKEN}",
               "--no-color"]
        if seed != "random":
            cmd += ["--seed", seed]
        env = {**os.environ, "SCHEMATHESIS_HOOKS": "hooks", "USM_PROTECTED_SIMS": ",".join(ids),
               "PYTHONPATH": f"{HERE}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
        run = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=1200)
        out = run.stdout + run.stderr
        assert run.returncode == 0, out[-12000:]
        assert "failures" not in out.splitlines()[-1], out[-4000:]
        # Every operation was tested, in every phase.
        doc = get(f"{http}/v1/openapi.json")
        operations = sum(len(item) for item in doc["paths"].values())
        assert f"Tested: {operations}" in out, out[-3000:]
        for phase in ("Coverage", "Fuzzing", "Stateful"):
            assert f"✅ {phase}" in out, out[-3000:]

        text = log.read_text()
        assert "panicked" not in text and "panic" not in text.lower(), text[-4000:]
        # The others' simulations went on at their rate.
        rates = steps_per_second(http, ids)
        for s in demos:
            now = get(f"{http}/v1/sims/{s['id']}")
            assert now["status"] == "running", now
            assert rates[s["id"]] >= 0.8 * s["step_hz"], (s["id"], rates[s["id"]], s["step_hz"])
    finally:
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=30)
        proc.stdout.close()
    assert code == 0, log.read_text()[-4000:]
