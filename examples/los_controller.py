"""The paper's control stack written in Python with numpy, driving a simulation in `direct`
mode in lockstep: LOS guidance (29), the CM PD law (28), the allocation matrix T(psi) (27)
with weighted minimum-norm allocation (32), and the joint heading law (33). The joint servo
(34) runs inside the server's dynamics. Its trajectory matches the server-side run of the
same scenario (tests/python/test_los_controller.py: within 1e-6 m).

With `usmd serve` running (REST 127.0.0.1:8080, Zenoh tcp/127.0.0.1:7447):

    python examples/los_controller.py scenarios/paper-case-1.json --steps 2000
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from usm_client import Client, ClientError


def wrap(a: float) -> float:
    """Angle into (-pi, pi], as the core's wrap_angle."""
    w = math.fmod(a, 2 * math.pi)
    if w < 0:
        w += 2 * math.pi
    return w - 2 * math.pi if w > math.pi else w


class LosStack:
    """LOS + CM PD + T(psi) allocation + joint heading for one scenario."""

    MAX_CONDITION = 1e8

    def __init__(self, scenario: dict):
        links = scenario["links"]
        if isinstance(links, dict):
            n = int(links["count"])
            half = np.full(n, links["length"] / 2)
            mass = np.full(n, float(links["mass"]))
        else:
            half = np.array([l["length"] / 2 for l in links])
            mass = np.array([float(l["mass"]) for l in links])
        self.n = len(half)
        self.half = half
        self.mass_fraction = mass / mass.sum()
        eff = scenario.get("effectors", [])
        self.eff_link = np.array([e["link"] - 1 for e in eff], dtype=int)
        self.eff_angle = np.array([e.get("angle", 0.0) for e in eff])
        self.eff_max = np.array([e.get("max_force", np.inf) or np.inf for e in eff])
        c = scenario["control"]
        line = c["guidance"]["path"]["line"]
        self.through = np.array(line["through"], dtype=float)
        self.gamma = float(line.get("angle", 0.0))
        self.lookahead = float(c["guidance"]["lookahead"])
        self.kp, self.kd = c["cm_pd"]["kp"], c["cm_pd"]["kd"]
        self.weights = np.array(c.get("allocation", {}).get("weights") or [1.0] * len(eff), dtype=float)
        self.k_psi = float(c.get("joint_heading_gain", 0.0))

    def link_positions(self, psi: np.ndarray, p_cm: np.ndarray) -> np.ndarray:
        """Link centres from the chain (3), shifted so that their mass-weighted mean is p_CM."""
        t = np.stack([np.cos(psi), np.sin(psi)], axis=1)
        steps = self.half[:-1, None] * t[:-1] + self.half[1:, None] * t[1:]
        pos = np.vstack([np.zeros(2), np.cumsum(steps, axis=0)])
        return pos + (p_cm - self.mass_fraction @ pos)

    def command(self, psi, p_cm, p_cm_dot):
        """(forces [N], joint setpoints [rad], cross-track [m]) for one state."""
        psi = np.asarray(psi, dtype=float)
        p_cm = np.asarray(p_cm, dtype=float)
        p_cm_dot = np.asarray(p_cm_dot, dtype=float)
        heading = psi[-1]  # (30)
        # (29) LOS in the path frame; the carrot is the projection plus the lookahead.
        tangent = np.array([math.cos(self.gamma), math.sin(self.gamma)])
        left = np.array([-tangent[1], tangent[0]])
        d = p_cm - self.through
        cross = float(d @ left)
        psi_ref = self.gamma - math.atan(cross / self.lookahead)
        carrot = self.through + (float(d @ tangent) + self.lookahead) * tangent
        # (28) CM PD.
        tau = np.array([
            self.kd * (0.0 - p_cm_dot[0]) + self.kp * (carrot[0] - p_cm[0]),
            self.kd * (0.0 - p_cm_dot[1]) + self.kp * (carrot[1] - p_cm[1]),
            self.kp * wrap(psi_ref - heading),
        ])
        # (27) T(psi): force directions and moment arms about the CM.
        pos = self.link_positions(psi, p_cm)[self.eff_link]
        a = psi[self.eff_link] + self.eff_angle
        s, c = np.sin(a), np.cos(a)
        arm = pos - p_cm
        T = np.vstack([c, s, arm[:, 0] * s - arm[:, 1] * c])
        # (32) weighted minimum norm: f = W^-1 T^T (T W^-1 T^T)^-1 tau, damped if ill-conditioned.
        A = (T / self.weights) @ T.T
        eig = np.linalg.eigvalsh(A)
        lo, hi = max(eig[0], 0.0), max(eig[-1], 0.0)
        if lo <= 0 or hi / lo > self.MAX_CONDITION:
            A = A + np.eye(3) * max((hi - self.MAX_CONDITION * lo) / (self.MAX_CONDITION - 1), 1e-300)
        f = (T.T @ np.linalg.solve(A, tau)) / self.weights
        f = np.clip(f, -self.eff_max, self.eff_max)
        # (33) joint heading: every joint bent by -k_psi times the heading error.
        q = -self.k_psi * wrap(psi_ref - heading) if self.k_psi != 0.0 else 0.0
        return f, np.full(self.n - 1, q), cross


def run(client: Client, sim: str, steps: int) -> list:
    """Drive a direct-mode lockstep simulation for ``steps`` steps; returns the states."""
    info = client.info(sim)
    if info.mode != "direct" or info.clock != "lockstep":
        raise ClientError(f"simulation {sim} must run in direct mode with the lockstep clock")
    stack = LosStack(json.loads(info.scenario_json))
    state = info.state
    states = []
    with client.states(sim, timeout=10.0) as stream:
        # A subscription takes a moment to reach the server; in lockstep the first state
        # would otherwise be missed (and a resent command would be a second step).
        time.sleep(0.3)
        for _ in range(steps):
            f, q, _ = stack.command(list(state.psi), (state.p_cm.x, state.p_cm.y), (state.p_cm_dot.x, state.p_cm_dot.y))
            client.send_actuation(sim, f, q)
            nxt = next(stream)
            while nxt.step <= state.step:
                nxt = next(stream)
            state = nxt
            states.append(state)
    return states


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scenario")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--connect", default="tcp/127.0.0.1:7447")
    p.add_argument("--http", default="http://127.0.0.1:8080")
    a = p.parse_args()
    scenario = json.load(open(a.scenario))
    scenario.update(mode="direct", clock="lockstep")
    with Client(connect=[a.connect], http=a.http) as c:
        sim = c.create(scenario)
        states = run(c, sim, a.steps)
        last = states[-1]
        print(f"{sim}: {len(states)} steps, t = {last.time_s:.2f} s, cross-track {last.cross_track:+.4f} m, "
              f"p_CM ({last.p_cm.x:+.4f}, {last.p_cm.y:+.4f}) m")
        c.delete(sim)


if __name__ == "__main__":
    main()
