"""usm_client: the Python client of usm-sim.

Speaks the Zenoh interface of ``usmd serve`` (client mode straight to a server's listener, no
router) and its REST API, and reads recordings (MCAP) into numpy arrays.

    from usm_client import Client
    with Client(connect=["tcp/127.0.0.1:7447"], http="http://127.0.0.1:8080") as c:
        sim = c.create(open("scenarios/paper-case-1.json").read())
        for state in c.states(sim, timeout=5.0):
            print(state.step, state.p_cm.x, state.p_cm.y)
            break

Modules: ``client`` (the Client), ``connection`` (the Zenoh session), ``streams``
(subscriptions), ``rest`` (the REST API), ``recordings`` (MCAP files), ``plot`` (the paper's
figures), ``vocab`` (keys and names, generated from usm-proto), ``usm_pb2`` (messages).
"""

from __future__ import annotations

from . import usm_pb2 as pb
from . import vocab
from .client import Client
from .errors import ClientError
from .recordings import Recording, read_recording
from .streams import MessageStream, Subscription

#: The Zenoh user of usm-sim's user/password authentication (``usm_proto::keys::ZENOH_AUTH_USER``).
ZENOH_AUTH_USER = vocab.ZENOH_AUTH_USER

__all__ = ["Client", "ClientError", "MessageStream", "Recording", "Subscription", "read_recording", "pb", "vocab"]
