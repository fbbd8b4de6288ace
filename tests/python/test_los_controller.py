"""examples/los_controller.py (the stack in numpy) against the server-side run (issue 5)."""

import importlib.util
import json
import time

from usm_client import Client
from usm_client.errors import ClientError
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
            # A subscription takes a moment to reach the server; on a loaded machine more
            # than any fixed wait: a run whose first states went out before it did is reset
            # and stepped again on a new subscription.
            theirs = {}
            for attempt in range(5):
                with c.states(reference, timeout=5) as stream:
                    time.sleep(0.3 * (attempt + 1))
                    c.step(reference, steps)
                    theirs = {}
                    try:
                        while len(theirs) < steps:
                            s = next(stream)
                            if s.step >= 1:
                                theirs[s.step] = s
                    except ClientError:
                        pass
                if len(theirs) == steps:
                    break
                print(f"attempt {attempt}: {len(theirs)} of {steps} reference states; reset")
                c.reset(reference)
            assert len(theirs) == steps, f"{len(theirs)} of {steps} reference states received"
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
