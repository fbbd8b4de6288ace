"""What the Python tests share: where the repository and usmd are, free loopback ports, and
a real `usmd serve` on them (started, waited for, stopped). Fixtures are in conftest.py."""

import json
import os
import pathlib
import socket
import subprocess
import time
import urllib.request

ROOT = pathlib.Path(__file__).resolve().parents[2]
USMD = os.environ.get("USMD_BIN", str(ROOT / "target" / "debug" / "usmd"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, record_dir: pathlib.Path, extra: tuple[str, ...] = ()):
        self.http = f"http://127.0.0.1:{free_port()}"
        self.zenoh = zenoh = f"tcp/127.0.0.1:{free_port()}"
        self.proc = subprocess.Popen(
            [USMD, "serve", "--http", self.http.removeprefix("http://"), "--zenoh-listen", zenoh,
             "--record-dir", str(record_dir), *extra],
            stdout=subprocess.PIPE, env={**os.environ, "RUST_LOG": "warn"}, text=True,
        )
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if line.startswith("usmd serving"):
                return
        raise RuntimeError("usmd did not start")

    def create(self, scenario: dict) -> dict:
        req = urllib.request.Request(self.http + "/v1/sims", data=json.dumps(scenario).encode(),
                                     headers={"content-type": "application/json"})
        with urllib.request.urlopen(req, timeout=10) as r:
            assert r.status == 201
            return json.load(r)

    def stop(self, sig) -> int:
        self.proc.send_signal(sig)
        code = self.proc.wait(timeout=20)
        self.proc.stdout.close()
        return code




def paper_case(n: int = 1, **extra) -> dict:
    """A shipped paper scenario, with fields changed."""
    s = json.loads((ROOT / "scenarios" / f"paper-case-{n}.json").read_text())
    s.update(extra)
    return s
