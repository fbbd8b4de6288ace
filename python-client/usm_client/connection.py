"""Opening the Zenoh session: client mode straight to a server's listener (no router, no
multicast scouting), or a json5 config file used as it is; the API token as credentials."""

from __future__ import annotations

import json
import os
from typing import Sequence

import zenoh

from . import vocab
from .errors import ClientError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def _authenticate(conf: zenoh.Config, api_token: str | None) -> None:
    if api_token:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(vocab.ZENOH_AUTH_USER))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(api_token))


def zenoh_config(connect: Sequence[str] | None, config_file: str | os.PathLike | None,
                 api_token: str | None) -> tuple[zenoh.Config, list[str]]:
    """The session's config and the endpoints it connects to."""
    if config_file is None:
        endpoints = list(connect) if connect is not None else [DEFAULT_ENDPOINT]
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps(endpoints))
        conf.insert_json5("connect/timeout_ms", "3000")
        _authenticate(conf, api_token)
        return conf, endpoints
    name = os.fspath(config_file)
    try:
        conf = zenoh.Config.from_file(name)
        if connect is not None:
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        endpoints = json.loads(conf.get_json("connect/endpoints"))
        _authenticate(conf, api_token)
    except (zenoh.ZError, OSError, ValueError) as e:
        reason = str(e).split(" at /")[0]  # zenoh appends its source location
        raise ClientError(f"zenoh config {name}: {reason}") from e
    return conf, endpoints


def open_session(conf: zenoh.Config, endpoints: Sequence[str]) -> zenoh.Session:
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        raise ClientError(f"cannot reach a usm-sim server at {', '.join(endpoints)}: {e}") from e


def key(sim: str, suffix: str) -> str:
    """The key of a simulation's channel or queryable (``vocab.TOPICS``, ``INFO``, ``CONTROL``)."""
    return f"{vocab.SIMS}/{sim}/{suffix}"
