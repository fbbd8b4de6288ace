"""usm_client: the Python client of usm-sim.

Speaks the Zenoh interface of ``usmd serve`` (client mode straight to a server's listener, no
router) and its REST API, and reads recordings (MCAP) into numpy arrays.

    from usm_client import Client
    with Client(connect=["tcp/127.0.0.1:7447"], http="http://127.0.0.1:8080") as c:
        sim = c.create(open("scenarios/paper-case-1.json").read())
        for state in c.states(sim, timeout=5.0):
            print(state.step, state.p_cm.x, state.p_cm.y)
            break
"""

from __future__ import annotations

import json
import os
import queue
import threading
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import zenoh

from . import usm_pb2 as pb

__all__ = ["Client", "ClientError", "Recording", "read_recording", "pb"]


class ClientError(Exception):
    """A request failed; the message says what and why (the server's reason when it gave one)."""


#: The Zenoh user of usm-sim's user/password authentication (``usm_proto::keys::ZENOH_AUTH_USER``).
ZENOH_AUTH_USER = "usm"


def _key(sim: str, suffix: str) -> str:
    return f"usm/v1/sims/{sim}/{suffix}"


class Subscription:
    """A live subscription; ``close()`` (or leaving a ``with`` block) ends it."""

    def __init__(self, sub):
        self._sub = sub

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> "Subscription":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class MessageStream:
    """An iterator over decoded messages of one key. It subscribes when created (so nothing
    published after the call is missed); ``close()`` ends it."""

    def __init__(self, client: "Client", key: str, cls, timeout: float | None):
        self._q: queue.Queue = queue.Queue()
        self._key = key
        self._timeout = timeout
        self._sub = client._subscribe(key, cls, self._q.put)

    def __iter__(self) -> "MessageStream":
        return self

    def __next__(self):
        try:
            return self._q.get(timeout=self._timeout)
        except queue.Empty:
            raise ClientError(f"no message on {self._key} within {self._timeout} s") from None

    def close(self) -> None:
        self._sub.close()

    def __enter__(self) -> "MessageStream":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Client:
    """A connection to one or more ``usmd`` servers.

    Args:
        connect: Zenoh endpoints of servers (default ``tcp/127.0.0.1:7447``, or with
            ``zenoh_config`` the file's endpoints, which ``connect`` replaces when given).
        http: base URL of a server's REST API, for :meth:`create` and :meth:`delete`.
        timeout: seconds that queries and REST requests wait for their answer, and the
            default silence after which :meth:`states` and :meth:`events` give up.
        zenoh_config: a Zenoh json5 config file used as it is (TLS, credentials, a router,
            the LowLatency transport of ``client-rs/zenoh-lowlatency-client.example.json5``).
        api_token: the token of a server started with ``--api-token``: presented as Zenoh
            credentials (such a server refuses sessions without them) and sent as the bearer
            token of every REST request; default the ``USM_API_TOKEN`` environment variable.

    Raises:
        ClientError: when no endpoint can be reached (the message names them), or the config
            file cannot be read (the message names the file).
    """

    def __init__(self, connect: Sequence[str] | None = None, http: str = "http://127.0.0.1:8080",
                 timeout: float = 5.0, zenoh_config: str | os.PathLike | None = None,
                 api_token: str | None = None):
        self.http = http.rstrip("/")
        self.timeout = timeout
        self.api_token = api_token if api_token is not None else os.environ.get("USM_API_TOKEN") or None
        if zenoh_config is None:
            self.endpoints = list(connect) if connect is not None else ["tcp/127.0.0.1:7447"]
            conf = zenoh.Config()
            conf.insert_json5("mode", '"client"')
            conf.insert_json5("scouting/multicast/enabled", "false")
            conf.insert_json5("connect/endpoints", json.dumps(self.endpoints))
            conf.insert_json5("connect/timeout_ms", "3000")
            self._authenticate(conf)
        else:
            try:
                conf = zenoh.Config.from_file(os.fspath(zenoh_config))
                if connect is not None:
                    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
                self.endpoints = json.loads(conf.get_json("connect/endpoints"))
                self._authenticate(conf)
            except Exception as e:  # zenoh raises its own ZError
                reason = str(e).split(" at /")[0]  # zenoh appends its source location
                raise ClientError(f"zenoh config {os.fspath(zenoh_config)}: {reason}") from e
        try:
            self.session = zenoh.open(conf)
        except Exception as e:  # zenoh raises its own ZError
            raise ClientError(f"cannot reach a usm-sim server at {', '.join(self.endpoints)}: {e}") from e
        # Commands are fire-and-forget on the bus; the server answers a bad one with a
        # rejection event. Those of simulations this client commanded are kept here and
        # raised by the next call for that simulation (or by check()).
        self._lock = threading.Lock()
        self._rejections: dict[str, list[str]] = {}
        self._watched: dict[str, Subscription] = {}

    def _authenticate(self, conf) -> None:
        # The user name is usm_proto::keys::ZENOH_AUTH_USER (a test checks they agree).
        if self.api_token:
            conf.insert_json5("transport/auth/usrpwd/user", json.dumps(ZENOH_AUTH_USER))
            conf.insert_json5("transport/auth/usrpwd/password", json.dumps(self.api_token))

    def close(self) -> None:
        """Close the Zenoh session."""
        self.session.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # Discovery -----------------------------------------------------------------------------

    def _liveliness(self, key: str, prefix: str) -> list[str]:
        out = set()
        for reply in self.session.liveliness().get(key, timeout=self.timeout):
            if reply.ok is not None:
                k = str(reply.ok.key_expr)
                if k.startswith(prefix):
                    out.add(k[len(prefix):])
        return sorted(out)

    def list_sims(self) -> list[str]:
        """Ids of the simulations (and replays) alive on the bus, of every connected server."""
        return self._liveliness("usm/v1/sims/*", "usm/v1/sims/")

    def list_servers(self) -> list[str]:
        """Ids of the servers alive on the bus."""
        return self._liveliness("usm/v1/servers/*", "usm/v1/servers/")

    # Queries -------------------------------------------------------------------------------

    def _query(self, sim: str, suffix: str, payload: bytes | None = None) -> bytes:
        kwargs = {"timeout": self.timeout}
        if payload is not None:
            kwargs["payload"] = payload
        for reply in self.session.get(_key(sim, suffix), **kwargs):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            raise ClientError(f"simulation {sim}: {reply.err.payload.to_string()}")
        raise ClientError(f"no simulation {sim!r} answered (is it running, and is this client connected to its server?)")

    def info(self, sim: str) -> pb.SimInfo:
        """Scenario, robot, status, counters and current state of a simulation."""
        info = pb.SimInfo()
        info.ParseFromString(self._query(sim, "info"))
        return info

    def control(self, sim: str, action: int, steps: int = 0, real_time_factor: float = 0.0,
                seek_time_s: float = 0.0) -> pb.SimInfo:
        """A control request (``pb.CONTROL_ACTION_*``); a refusal raises with the server's reason."""
        req = pb.ControlRequest(action=action, steps=steps, real_time_factor=real_time_factor, seek_time_s=seek_time_s)
        reply = pb.ControlReply()
        reply.ParseFromString(self._query(sim, "control", req.SerializeToString()))
        if not reply.ok:
            raise ClientError(f"simulation {sim}: {reply.error}")
        return reply.info

    def pause(self, sim: str) -> pb.SimInfo:
        return self.control(sim, pb.CONTROL_ACTION_PAUSE)

    def resume(self, sim: str) -> pb.SimInfo:
        return self.control(sim, pb.CONTROL_ACTION_RESUME)

    def reset(self, sim: str) -> pb.SimInfo:
        return self.control(sim, pb.CONTROL_ACTION_RESET)

    def step(self, sim: str, steps: int = 1) -> pb.SimInfo:
        """Step a paused or lockstep simulation."""
        return self.control(sim, pb.CONTROL_ACTION_STEP, steps=steps)

    def set_real_time_factor(self, sim: str, rtf: float) -> pb.SimInfo:
        return self.control(sim, pb.CONTROL_ACTION_SET_REAL_TIME_FACTOR, real_time_factor=rtf)

    # State and events ----------------------------------------------------------------------

    def _subscribe(self, key: str, cls, callback: Callable) -> Subscription:
        def on_sample(sample):
            m = cls()
            try:
                m.ParseFromString(sample.payload.to_bytes())
            except Exception:
                return
            callback(m)

        return Subscription(self.session.declare_subscriber(key, on_sample))

    def subscribe_state(self, sim: str, callback: Callable[[pb.State], None]) -> Subscription:
        """Call ``callback`` with every decoded state of ``sim`` (on Zenoh's thread)."""
        return self._subscribe(_key(sim, "state"), pb.State, callback)

    def subscribe_events(self, sim: str, callback: Callable[[pb.Event], None]) -> Subscription:
        """Call ``callback`` with every event of ``sim`` (rejected commands with the reason, faults, ...)."""
        return self._subscribe(_key(sim, "events"), pb.Event, callback)

    def _iterate(self, key: str, cls, timeout: float | None) -> "MessageStream":
        return MessageStream(self, key, cls, timeout)

    def states(self, sim: str, timeout: float | None = None) -> MessageStream:
        """Iterate over the states of ``sim`` as they arrive; raises ClientError after ``timeout``
        s of silence (default: the client's ``timeout``; ``math.inf`` waits for ever)."""
        return self._iterate(_key(sim, "state"), pb.State, self._wait(timeout))

    def events(self, sim: str, timeout: float | None = None) -> MessageStream:
        """Iterate over the events of ``sim``; raises ClientError after ``timeout`` s of silence
        (default: the client's ``timeout``; ``math.inf`` waits for ever)."""
        return self._iterate(_key(sim, "events"), pb.Event, self._wait(timeout))

    def _wait(self, timeout: float | None) -> float | None:
        t = self.timeout if timeout is None else float(timeout)
        return None if t == float("inf") else t

    # Commands ------------------------------------------------------------------------------

    def _watch(self, sim: str) -> None:
        with self._lock:
            if sim in self._watched:
                return

        def on_event(ev: pb.Event) -> None:
            if ev.kind == pb.EVENT_KIND_COMMAND_REJECTED:
                with self._lock:
                    self._rejections.setdefault(sim, []).append(ev.message)

        sub = self.subscribe_events(sim, on_event)
        with self._lock:
            self._watched[sim] = sub

    def check(self, sim: str) -> None:
        """Raise ClientError with the server's reason if a command this client sent to ``sim``
        was rejected (wrong number of values, NaN, wrong mode, unknown simulation, ...)."""
        with self._lock:
            pending = self._rejections.pop(sim, [])
        if pending:
            raise ClientError(f"simulation {sim}: " + "; ".join(pending))

    def _put(self, sim: str, suffix: str, msg) -> None:
        self._watch(sim)
        self.check(sim)
        self.session.put(_key(sim, suffix), msg.SerializeToString())

    def send_effectors(self, sim: str, forces_n: Sequence[float]) -> None:
        """Effector forces f_p [N], one per effector (direct mode)."""
        self._put(sim, "cmd/effectors", pb.EffectorCommand(forces=list(map(float, forces_n))))

    def send_joints(self, sim: str, values: Sequence[float], kind: str = "setpoints") -> None:
        """Joint setpoints [rad] (``kind="setpoints"``) or torques [N m] (``"torques"``), n-1 values."""
        self._put(sim, "cmd/joints", pb.JointCommand(kind=_joint_kind(kind), values=list(map(float, values))))

    def send_actuation(self, sim: str, forces_n: Sequence[float], joint_values: Sequence[float],
                       kind: str = "setpoints") -> None:
        """Forces and joint values at once: checked together, one step in lockstep (direct mode)."""
        self._put(sim, "cmd/actuation", pb.ActuationCommand(
            forces=list(map(float, forces_n)), joint_kind=_joint_kind(kind), joint_values=list(map(float, joint_values))))

    def send_wrench(self, sim: str, wrench: Sequence[float]) -> None:
        """The desired CM wrench tau_CM = (F_x [N], F_y [N], M_z [N m]) for server-side
        allocation (wrench mode)."""
        fx, fy, mz = map(float, wrench)
        self._put(sim, "cmd/wrench", pb.WrenchCommand(wrench=pb.Wrench(fx=fx, fy=fy, mz=mz)))

    # REST ----------------------------------------------------------------------------------

    def _rest(self, method: str, path: str, body: bytes | None = None) -> tuple[int, dict]:
        headers = {"content-type": "application/json"}
        if self.api_token:
            headers["authorization"] = f"Bearer {self.api_token}"
        req = urllib.request.Request(self.http + path, data=body, method=method, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as r:
                text = r.read().decode()
                return r.status, (json.loads(text) if text else {})
        except urllib.error.HTTPError as e:
            text = e.read().decode()
            try:
                detail = json.loads(text).get("detail", text)
            except ValueError:
                detail = text
            raise ClientError(f"{method} {self.http}{path}: {e.code}: {detail}") from None
        except urllib.error.URLError as e:
            raise ClientError(f"{method} {self.http}{path}: {e.reason}") from None

    def create(self, scenario: str | dict) -> str:
        """Create a simulation from a scenario (file text or dict); returns its id."""
        text = scenario if isinstance(scenario, str) else json.dumps(scenario)
        _, v = self._rest("POST", "/v1/sims", text.encode())
        return v["id"]

    def delete(self, sim: str) -> None:
        self._rest("DELETE", f"/v1/sims/{sim}")


def _joint_kind(kind: str) -> int:
    kinds = {"setpoints": pb.JOINT_COMMAND_KIND_SETPOINTS, "torques": pb.JOINT_COMMAND_KIND_TORQUES}
    if kind not in kinds:
        raise ValueError(f"kind must be 'setpoints' or 'torques', got {kind!r}")
    return kinds[kind]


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
                    if topic.endswith("/state"):
                        s = pb.State()
                        s.ParseFromString(record.data)
                        rows.append(s)
                    elif topic.endswith("/events"):
                        e = pb.Event()
                        e.ParseFromString(record.data)
                        events.append(e)
        except Exception:  # the file ends where a crash cut it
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
