"""The product's vocabulary: key roots, channels, command kinds, status and control
action names.

Generated from usm-proto's `vocab` module (proto/src/vocab.rs); do not edit. A test in
usm-proto fails when this file differs; regenerate it with
`USM_BLESS=1 cargo test -p usm-proto vocab`.
"""

ROOT = "usm/v1"
SIMS = "usm/v1/sims"
SERVERS = "usm/v1/servers"
ZENOH_AUTH_USER = "usm"
INFO = "info"
CONTROL = "control"

# Channel suffix below usm/v1/sims/{id}/ -> protobuf message type.
TOPICS = {
    "state": "usm.v1.State",
    "cmd/effectors": "usm.v1.EffectorCommand",
    "cmd/joints": "usm.v1.JointCommand",
    "cmd/wrench": "usm.v1.WrenchCommand",
    "cmd/actuation": "usm.v1.ActuationCommand",
    "events": "usm.v1.Event",
}
STATE = "state"
EVENTS = "events"

# Command kind -> channel suffix.
COMMANDS = {
    "effectors": "cmd/effectors",
    "joints": "cmd/joints",
    "wrench": "cmd/wrench",
    "actuation": "cmd/actuation",
}

# SimStatus value -> name.
STATUS_NAMES = {
    0: "unspecified",
    1: "running",
    2: "paused",
    3: "faulted",
    4: "waiting",
    5: "replay",
    6: "finished",
}

# ControlAction value -> name.
CONTROL_ACTIONS = {
    1: "pause",
    2: "resume",
    3: "reset",
    4: "step",
    5: "real_time_factor",
    6: "seek",
}

# Hosting choices of a scenario (the first of each is the default).
MODES = ("server", "wrench", "direct")
CLOCKS = ("realtime", "fast", "lockstep")
AT_DURATION = ("finish", "pause", "continue")
