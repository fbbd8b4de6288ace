"""The client: discovery, queries, control, state and events, commands over Zenoh; create
and delete over REST. Commands are fire-and-forget on the bus; a rejection comes back as an
event and is raised by the next call for that simulation."""

from __future__ import annotations

import json
import os
import threading
from typing import Callable, Sequence

from . import connection, vocab
from . import usm_pb2 as pb
from .errors import ClientError
from .rest import Rest
from .streams import MessageStream, Subscription, subscribe


def _joint_kind(kind: str) -> int:
    kinds = {"setpoints": pb.JOINT_COMMAND_KIND_SETPOINTS, "torques": pb.JOINT_COMMAND_KIND_TORQUES}
    if kind not in kinds:
        raise ValueError(f"kind must be 'setpoints' or 'torques', got {kind!r}")
    return kinds[kind]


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
        token = api_token if api_token is not None else os.environ.get("USM_API_TOKEN") or None
        self._rest = Rest(http, timeout, token)
        conf, self.endpoints = connection.zenoh_config(connect, zenoh_config, token)
        self.session = connection.open_session(conf, self.endpoints)
        self._lock = threading.Lock()
        self._rejections: dict[str, list[str]] = {}
        self._watched: dict[str, Subscription] = {}

    @property
    def http(self) -> str:
        return self._rest.http

    @property
    def timeout(self) -> float:
        return self._rest.timeout

    @property
    def api_token(self) -> str | None:
        return self._rest.api_token

    @api_token.setter
    def api_token(self, token: str | None) -> None:
        """The bearer token of the next REST requests (the Zenoh session keeps its own)."""
        self._rest.api_token = token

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
        return self._liveliness(vocab.SIMS + "/*", vocab.SIMS + "/")

    def list_servers(self) -> list[str]:
        """Ids of the servers alive on the bus."""
        return self._liveliness(vocab.SERVERS + "/*", vocab.SERVERS + "/")

    # Queries -------------------------------------------------------------------------------

    def _query(self, sim: str, suffix: str, payload: bytes | None = None) -> bytes:
        kwargs = {"timeout": self.timeout}
        if payload is not None:
            kwargs["payload"] = payload
        for reply in self.session.get(connection.key(sim, suffix), **kwargs):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            raise ClientError(f"simulation {sim}: {reply.err.payload.to_string()}")
        raise ClientError(f"no simulation {sim!r} answered (is it running, and is this client connected to its server?)")

    def info(self, sim: str) -> pb.SimInfo:
        """Scenario, robot, status, counters and current state of a simulation."""
        info = pb.SimInfo()
        info.ParseFromString(self._query(sim, vocab.INFO))
        return info

    def control(self, sim: str, action: int, steps: int = 0, real_time_factor: float = 0.0,
                seek_time_s: float = 0.0) -> pb.SimInfo:
        """A control request (``pb.CONTROL_ACTION_*``); a refusal raises with the server's reason."""
        req = pb.ControlRequest(action=action, steps=steps, real_time_factor=real_time_factor, seek_time_s=seek_time_s)
        reply = pb.ControlReply()
        reply.ParseFromString(self._query(sim, vocab.CONTROL, req.SerializeToString()))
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

    def subscribe_state(self, sim: str, callback: Callable[[pb.State], None]) -> Subscription:
        """Call ``callback`` with every decoded state of ``sim`` (on Zenoh's thread)."""
        return subscribe(self.session, connection.key(sim, vocab.STATE), pb.State, callback)

    def subscribe_events(self, sim: str, callback: Callable[[pb.Event], None]) -> Subscription:
        """Call ``callback`` with every event of ``sim`` (rejected commands with the reason, faults, ...)."""
        return subscribe(self.session, connection.key(sim, vocab.EVENTS), pb.Event, callback)

    def states(self, sim: str, timeout: float | None = None) -> MessageStream:
        """Iterate over the states of ``sim`` as they arrive; raises ClientError after ``timeout``
        s of silence (default: the client's ``timeout``; ``math.inf`` waits for ever)."""
        return MessageStream(self.session, connection.key(sim, vocab.STATE), pb.State, self._wait(timeout))

    def events(self, sim: str, timeout: float | None = None) -> MessageStream:
        """Iterate over the events of ``sim``; raises ClientError after ``timeout`` s of silence
        (default: the client's ``timeout``; ``math.inf`` waits for ever)."""
        return MessageStream(self.session, connection.key(sim, vocab.EVENTS), pb.Event, self._wait(timeout))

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

    def _put(self, sim: str, command: str, msg) -> None:
        self._watch(sim)
        self.check(sim)
        self.session.put(connection.key(sim, vocab.COMMANDS[command]), msg.SerializeToString())

    def send_effectors(self, sim: str, forces_n: Sequence[float]) -> None:
        """Effector forces f_p [N], one per effector (direct mode)."""
        self._put(sim, "effectors", pb.EffectorCommand(forces=list(map(float, forces_n))))

    def send_joints(self, sim: str, values: Sequence[float], kind: str = "setpoints") -> None:
        """Joint setpoints [rad] (``kind="setpoints"``) or torques [N m] (``"torques"``), n-1 values."""
        self._put(sim, "joints", pb.JointCommand(kind=_joint_kind(kind), values=list(map(float, values))))

    def send_actuation(self, sim: str, forces_n: Sequence[float], joint_values: Sequence[float],
                       kind: str = "setpoints") -> None:
        """Forces and joint values at once: checked together, one step in lockstep (direct mode)."""
        self._put(sim, "actuation", pb.ActuationCommand(
            forces=list(map(float, forces_n)), joint_kind=_joint_kind(kind), joint_values=list(map(float, joint_values))))

    def send_wrench(self, sim: str, wrench: Sequence[float]) -> None:
        """The desired CM wrench tau_CM = (F_x [N], F_y [N], M_z [N m]) for server-side
        allocation (wrench mode)."""
        fx, fy, mz = map(float, wrench)
        self._put(sim, "wrench", pb.WrenchCommand(wrench=pb.Wrench(fx=fx, fy=fy, mz=mz)))

    # REST ----------------------------------------------------------------------------------

    def create(self, scenario: str | dict) -> str:
        """Create a simulation from a scenario (file text or dict); returns its id."""
        text = scenario if isinstance(scenario, str) else json.dumps(scenario)
        _, v = self._rest.request("POST", "/v1/sims", text.encode())
        return v["id"]

    def delete(self, sim: str) -> None:
        self._rest.request("DELETE", f"/v1/sims/{sim}")
