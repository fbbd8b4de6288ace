"""Issue 22: the request schemas of `/v1/openapi.json` are as exact as JSON Schema can make
them, and the server agrees with them.

`POST /v1/replays/{id}/control` takes one object per action: `{"action": "rate"}` without its
`rate`, or `seek` without `time_s`, used to be valid by the document and refused with 422 by
the server. Here the document's own schema, with its `$ref`s resolved by a real JSON Schema
validator (`jsonschema_rs`, the one Schemathesis checks with, installed with it), says which
bodies are valid, and
a real replay of a real server answers each: 200 for every valid one, 400 or 422 (naming the
field) for every invalid one.
"""

import json
import time
import urllib.error
import urllib.request

import jsonschema_rs
import pytest

from harness import paper_case

VALID = [
    {"action": "pause"},
    {"action": "seek", "time_s": 1},
    {"action": "seek", "time_s": 0.5},
    {"action": "rate", "rate": 4},
    {"action": "rate", "rate": 0.001},
    {"action": "resume"},
    {"action": "reset"},
]
# Each with the field the server names in its refusal (None: a 400, not the JSON it takes).
INVALID = [
    ({"action": "rate"}, "rate"),
    ({"action": "seek"}, "time_s"),
    ({"action": "seek", "time_s": None}, "time_s"),
    # Another action's field as null: refused by the schema, so by the server too.
    ({"action": "pause", "time_s": None}, "time_s"),
    ({"action": "resume", "rate": None}, "rate"),
    ({"action": "pause", "rate": 2}, "rate"),
    ({"action": "rate", "rate": 2, "time_s": 1}, "time_s"),
    ({"action": "resume", "time_s": 3}, "time_s"),
    ({"action": "seek", "time_s": -1}, "time_s"),
    ({"action": "rate", "rate": 0}, "rate"),
    ({"action": "rate", "rate": 20000}, "rate"),
    ({"action": "jump"}, None),
    ({"action": "pause", "speed": 1}, None),
    ({}, None),
]


def get(server, path):
    with urllib.request.urlopen(server.http + path, timeout=10) as r:
        return json.load(r)


def post(server, path, body=None):
    """(status, parsed body) of a POST; a body is sent as JSON."""
    data = json.dumps(body).encode() if body is not None else None
    headers = {"content-type": "application/json"} if body is not None else {}
    req = urllib.request.Request(server.http + path, data=data, headers=headers, method="POST")
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.load(r)
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"null")


def request_schema(doc, path, method="post"):
    """A validator of an operation's JSON request body, its `$ref`s resolved in `doc`."""
    schema = doc["paths"][path][method]["requestBody"]["content"]["application/json"]["schema"]
    root = {**schema, "components": doc["components"]}
    return jsonschema_rs.Draft202012Validator(root)


@pytest.fixture(scope="module")
def doc(server):
    return get(server, "/v1/openapi.json")


@pytest.fixture(scope="module")
def replay(server):
    """A running replay of a two-second recording, in a loop."""
    status, sim = post(server, "/v1/sims", paper_case(1))
    assert status == 201, sim
    status, rec = post(server, f"/v1/sims/{sim['id']}/recording/start")
    assert status == 201, rec
    time.sleep(2.0)
    status, _ = post(server, f"/v1/sims/{sim['id']}/recording/stop")
    assert status in (200, 202)
    status, r = post(server, "/v1/replays", {"recording": rec["recording"], "loop": True})
    assert status == 201, r
    return r["id"]


def test_the_replay_control_schema_has_one_variant_per_action(doc):
    v = request_schema(doc, "/v1/replays/{id}/control")
    for body in VALID:
        assert v.is_valid(body), (body, [e.message for e in v.iter_errors(body)])
    for body, _ in INVALID:
        assert not v.is_valid(body), f"{body} is valid by /v1/openapi.json, and the server refuses it"


def test_the_server_accepts_what_the_schema_says_and_refuses_the_rest(server, doc, replay):
    v = request_schema(doc, "/v1/replays/{id}/control")
    path = f"/v1/replays/{replay}/control"
    for body in VALID:
        assert v.is_valid(body)
        status, answer = post(server, path, body)
        assert status == 200, (body, status, answer)
    for body, field in INVALID:
        assert not v.is_valid(body)
        status, answer = post(server, path, body)
        if field is None:
            assert status == 400, (body, status, answer)
        else:
            assert (status, answer.get("field")) == (422, field), (body, status, answer)
            assert field in answer["detail"], answer


def test_no_other_request_body_is_refused_when_valid_by_its_schema(server, doc):
    """The other request bodies that have no rule JSON Schema cannot say: a schema-valid body
    is accepted (the operations with such rules are listed in docs/rest.md)."""
    status, sim = post(server, "/v1/sims", paper_case(1))
    assert status == 201, sim
    sid = sim["id"]
    rate = request_schema(doc, "/v1/sims/{id}/real_time_factor")
    for body in ({"real_time_factor": 2}, {"real_time_factor": 0.5}):
        assert rate.is_valid(body)
        assert post(server, f"/v1/sims/{sid}/real_time_factor", body)[0] == 200, body
    for body in ({}, {"real_time_factor": 0}, {"real_time_factor": 2, "steps": 1}):
        assert not rate.is_valid(body), body
        assert post(server, f"/v1/sims/{sid}/real_time_factor", body)[0] in (400, 422), body
    assert post(server, f"/v1/sims/{sid}/pause")[0] == 200
    step = request_schema(doc, "/v1/sims/{id}/step")
    for body in ({"steps": 3}, {}):
        assert step.is_valid(body)
        status, answer = post(server, f"/v1/sims/{sid}/step", body)
        assert status == 200, (body, status, answer)
    for body in ({"steps": 0}, {"steps": 2, "rate": 1}):
        assert not step.is_valid(body), body
        assert post(server, f"/v1/sims/{sid}/step", body)[0] in (400, 422), body
