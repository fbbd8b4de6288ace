"""Draw the paper's figures from a recording:

    python -m usm_client.plot RECORDING.mcap [--out DIR]

heading.png (the head link's heading psi_n and its reference), cross_track.png, path.png (the
CM path, with the x axis as the desired path) and forces.png (effector forces over time), into
DIR (the current directory by default). Needs matplotlib: pip install ./python-client[plot].
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from .recordings import read_recording


def plot(recording: str, out: str = ".") -> list[pathlib.Path]:
    """Write the figures of ``recording`` into ``out``; returns the files written."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:
        raise SystemExit("usm_client.plot needs matplotlib: pip install './python-client[plot]'") from e
    r = read_recording(recording)
    if len(r.t) == 0:
        raise SystemExit(f"{recording}: no state in the recording")
    outdir = pathlib.Path(out)
    outdir.mkdir(parents=True, exist_ok=True)
    name = r.scenario.get("name", r.sim_id)
    written = []

    def save(fig, file):
        path = outdir / file
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(r.t, r.psi[:, -1], label="heading psi_n")
    ax.plot(r.t, r.heading_ref, "--", label="reference psi_ref")
    ax.set(xlabel="t [s]", ylabel="[rad]", title=f"{name}: heading")
    ax.legend()
    save(fig, "heading.png")

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(r.t, r.cross_track)
    ax.axhline(0.0, color="grey", lw=0.5)
    ax.set(xlabel="t [s]", ylabel="e [m]", title=f"{name}: cross-track error")
    save(fig, "cross_track.png")

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(r.p_cm[:, 0], r.p_cm[:, 1], label="p_CM")
    ax.axhline(0.0, color="grey", lw=0.8, ls="--", label="desired path")
    ax.set(xlabel="x [m]", ylabel="y [m]", title=f"{name}: CM path")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend()
    save(fig, "path.png")

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for k in range(r.effector_forces.shape[1] if r.effector_forces.ndim == 2 else 0):
        ax.plot(r.t, r.effector_forces[:, k], label=f"f_{k + 1}")
    ax.set(xlabel="t [s]", ylabel="[N]", title=f"{name}: effector forces")
    ax.legend()
    save(fig, "forces.png")
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m usm_client.plot", description=__doc__.split("\n\n")[0])
    p.add_argument("recording")
    p.add_argument("--out", default=".", help="directory for the PNG files (default: the current one)")
    a = p.parse_args(argv)
    for f in plot(a.recording, a.out):
        print(f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
