"""The one exception the client raises for a failed request."""

from __future__ import annotations


class ClientError(Exception):
    """A request failed; the message says what and why (the server's reason when it gave one)."""
