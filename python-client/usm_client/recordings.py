"""Recordings (MCAP) read into numpy arrays, with the standard ``mcap`` stream reader, so
that a file a crash cut short is read up to the damage."""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field

import numpy as np
from google.protobuf.message import DecodeError

from . import usm_pb2 as pb
from . import vocab
from .errors import ClientError


@dataclass
class Recording:
    """A recorded session as numpy arrays, one row per recorded state (in file order)."""

    sim_id: str
    scenario: dict
    step: np.ndarray
    t: np.ndarray
    p_cm: np.ndarray
    p_cm_dot: np.ndarray
    psi: np.ndarray
    psi_dot: np.ndarray
    effector_forces: np.ndarray
    joint_torques: np.ndarray
    cross_track: np.ndarray
    heading_ref: np.ndarray
    events: list = field(default_factory=list)
    truncated: bool = False


def read_recording(path: str) -> Recording:
    """Read a usm-sim recording (MCAP) into numpy arrays; a file cut short by a crash is read
    up to the damage (``truncated`` is then True)."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Metadata
    from mcap.stream_reader import StreamReader

    rows: list[pb.State] = []
    events: list[pb.Event] = []
    meta: dict = {}
    channels: dict = {}
    truncated = False
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, emit_chunks=False).records:
                if isinstance(record, Metadata):
                    meta[record.name] = dict(record.metadata)
                elif isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message):
                    topic = channels.get(record.channel_id, "")
                    if topic.endswith("/" + vocab.STATE):
                        s = pb.State()
                        s.ParseFromString(record.data)
                        rows.append(s)
                    elif topic.endswith("/" + vocab.EVENTS):
                        e = pb.Event()
                        e.ParseFromString(record.data)
                        events.append(e)
        # Where a crash cut the file: a record or chunk ends early, a length or a checksum
        # does not hold, the last message is incomplete.
        except (McapError, struct.error, DecodeError, EOFError):
            truncated = True
    if "usm.session" not in meta:
        raise ClientError(f"{path}: not a usm-sim recording (no usm.session metadata)")

    def arr(f):
        return np.array([f(s) for s in rows], dtype=float)

    return Recording(
        sim_id=meta["usm.session"].get("sim_id", ""),
        scenario=json.loads(meta.get("usm.scenario", {}).get("json", "{}")),
        step=np.array([s.step for s in rows], dtype=np.int64),
        t=arr(lambda s: s.time_s),
        p_cm=np.array([[s.p_cm.x, s.p_cm.y] for s in rows], dtype=float).reshape(-1, 2),
        p_cm_dot=np.array([[s.p_cm_dot.x, s.p_cm_dot.y] for s in rows], dtype=float).reshape(-1, 2),
        psi=np.array([list(s.psi) for s in rows], dtype=float),
        psi_dot=np.array([list(s.psi_dot) for s in rows], dtype=float),
        effector_forces=np.array([list(s.effector_forces) for s in rows], dtype=float),
        joint_torques=np.array([list(s.joint_torques) for s in rows], dtype=float),
        cross_track=arr(lambda s: s.cross_track),
        heading_ref=arr(lambda s: s.heading_ref),
        events=events,
        truncated=truncated,
    )
