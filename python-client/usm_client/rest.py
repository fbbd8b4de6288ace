"""The REST API of a server: JSON requests with the bearer token, problem details as errors."""

from __future__ import annotations

import json
import urllib.error
import urllib.request

from .errors import ClientError


class Rest:
    """Requests to one server's REST API (``http``: its base URL)."""

    def __init__(self, http: str, timeout: float, api_token: str | None):
        self.http = http.rstrip("/")
        self.timeout = timeout
        self.api_token = api_token

    def request(self, method: str, path: str, body: bytes | None = None) -> tuple[int, dict]:
        """Send one request; returns the status and the JSON answer, or raises ClientError
        with the server's ``detail``."""
        headers = {"content-type": "application/json"}
        if self.api_token:
            headers["authorization"] = f"Bearer {self.api_token}"
        req = urllib.request.Request(self.http + path, data=body, method=method, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as r:
                text = r.read().decode()
                return r.status, (json.loads(text) if text else {})
        except urllib.error.HTTPError as e:
            text = e.read().decode(errors="replace")
            try:
                doc = json.loads(text)
            except ValueError:
                doc = None
            detail = doc.get("detail", text) if isinstance(doc, dict) else text
            raise ClientError(f"{method} {self.http}{path}: {e.code}: {detail}") from None
        except urllib.error.URLError as e:
            raise ClientError(f"{method} {self.http}{path}: {e.reason}") from None
