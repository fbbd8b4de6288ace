"""examples/los_controller.py (the stack in numpy) against the server-side run (issue 5)."""

import importlib.util
import json
import time

from usm_client import Client
from harness import ROOT, Server


def test_numpy_stack_in_lockstep_matches_the_server_side_run(tmp_path):
    spec = importlib.util.spec_from_file_location("los", ROOT / "examples" / "los_controller.py")
    los = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(los)
    server = Server(tmp_path)
    try:
        with Client(connect=[server.zenoh], http=server.http) as c:
            base = json.loads((ROOT / "scenarios" / "paper-case-1.json").read_text())
            direct = c.create({**base, "mode": "direct", "clock": "lockstep"})
            reference = c.create({**base, "clock": "lockstep"})
            time.sleep(0.3)
            steps = 400
            ours = los.run(c, direct, steps)
            with c.states(reference, timeout=10) as stream:
                time.sleep(0.3)  # a subscription takes a moment to reach the server
                c.step(reference, steps)
                theirs = {}
                while len(theirs) < steps:
                    s = next(stream)
                    if s.step >= 1:
                        theirs[s.step] = s
            worst = 0.0
            for s in ours:
                r = theirs[s.step]
                worst = max(worst, abs(s.p_cm.x - r.p_cm.x), abs(s.p_cm.y - r.p_cm.y))
                worst = max(worst, max(abs(a - b) for a, b in zip(s.psi, r.psi)))
            print(f"numpy stack vs server side over {steps} steps: max difference {worst:.3e}")
            assert worst < 1e-6, worst
            assert abs(ours[-1].cross_track) < abs(ours[0].cross_track)
    finally:
        server.stop(15)
