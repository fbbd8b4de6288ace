"""Schemathesis hooks for `test_api_conformance.py`.

The demo simulations stand for other users' work on the same server: the generated
requests never change them (a pause or a delete of someone else's simulation is allowed by
design: there is one token), so that the test can check afterwards that they stepped on at
their rate while everything else was thrown at the server.
"""

import os

import schemathesis

PROTECTED = set(filter(None, os.environ.get("USM_PROTECTED_SIMS", "").split(",")))


@schemathesis.hook
def map_case(ctx, case):
    params = case.path_parameters or {}
    if case.method.upper() not in ("GET", "HEAD") and params.get("id") in PROTECTED:
        params["id"] = params["id"] + "-not-yours"
    return case
