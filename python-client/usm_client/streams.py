"""Subscriptions: a callback per decoded message, or an iterator with a bounded wait."""

from __future__ import annotations

import queue
from typing import Callable

import zenoh
from google.protobuf.message import DecodeError

from .errors import ClientError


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


def subscribe(session: zenoh.Session, key: str, cls, callback: Callable) -> Subscription:
    """Call ``callback`` with every message on ``key`` decoded as ``cls`` (an undecodable
    sample is skipped: it is not one of ours)."""

    def on_sample(sample):
        m = cls()
        try:
            m.ParseFromString(sample.payload.to_bytes())
        except DecodeError:
            return
        callback(m)

    return Subscription(session.declare_subscriber(key, on_sample))


class MessageStream:
    """An iterator over decoded messages of one key. It subscribes when created (so nothing
    published after the call is missed); ``close()`` ends it."""

    def __init__(self, session: zenoh.Session, key: str, cls, timeout: float | None):
        self._q: queue.Queue = queue.Queue()
        self._key = key
        self._timeout = timeout
        self._sub = subscribe(session, key, cls, self._q.put)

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
