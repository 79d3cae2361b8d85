"""A client of ``probgrasp serve`` for a robot program: plain HTTP (``urllib``), no JAX, no numpy.

>>> c = SessionClient("http://127.0.0.1:8765", token=None)         # doctest: +SKIP
>>> c.create("cup-1", engine="smc")                                 # doctest: +SKIP
>>> while not (plan := c.plan("cup-1"))["stop"]:                    # doctest: +SKIP
...     d1, d2, t1, t2 = robot.close_fingers_at(plan["grasp"])
...     c.observe("cup-1", d1, d2, touched1=t1, touched2=t2)

Every method returns the server's JSON; a refusal raises :class:`ServerError` carrying the
HTTP status and the server's ``error`` line (``<field>: <what is wrong>``).
"""

from __future__ import annotations

import json
import urllib.error
import urllib.parse
import urllib.request

__all__ = ["SessionClient", "ServerError"]


class ServerError(RuntimeError):
    """The server refused a request: ``status`` (HTTP) and ``error`` (its one-line reason)."""

    def __init__(self, status: int, error: str):
        super().__init__(f"{status}: {error}")
        self.status, self.error = status, error


class SessionClient:
    """The sessions of one ``probgrasp serve`` at ``url`` (``token``: its ``--token``)."""

    def __init__(self, url: str = "http://127.0.0.1:8765", *, token: str | None = None,
                 timeout: float = 120.0):
        self.url, self.token, self.timeout = url.rstrip("/"), token, timeout

    def health(self) -> dict:
        return self._call("GET", "/health")

    def sessions(self) -> list[str]:
        return self._call("GET", "/sessions")["sessions"]

    def create(self, name: str, **fields) -> dict:
        """A new session ``name`` (``scenario``, ``engine``, ``seed``, ``particles``, ``plugins``)."""
        return self._call("POST", "/sessions", {"name": name, **fields})

    def show(self, name: str) -> dict:
        return self._call("GET", f"/sessions/{_quote(name)}")

    def plan(self, name: str) -> dict:
        """The next grasp: ``{"attempt", "grasp", "p_stable", "stop", "reason"}``."""
        return self._call("POST", f"/sessions/{_quote(name)}/plan", {})

    def observe(self, name: str, d1: float, d2: float, *, touched1=True, touched2=True, stable=None,
                grasp=None, force: bool = False) -> dict:
        """Record the readings of the planned grasp (or of ``grasp``); the attempt's record."""
        body = {"d1": d1, "d2": d2, "touched1": bool(touched1), "touched2": bool(touched2), "force": force}
        if stable is not None:
            body["stable"] = int(stable)
        if grasp is not None:
            body["grasp"] = [float(v) for v in grasp]
        return self._call("POST", f"/sessions/{_quote(name)}/observe", body)

    def _call(self, method: str, path: str, body: dict | None = None):
        data = None if body is None else json.dumps(body).encode()
        headers = {"Accept": "application/json"}
        if data is not None:
            headers["Content-Type"] = "application/json"
        if self.token is not None:
            headers["Authorization"] = f"Bearer {self.token}"
        req = urllib.request.Request(self.url + path, data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                return json.loads(resp.read())
        except urllib.error.HTTPError as e:
            raw = e.read()
            try:
                error = json.loads(raw)["error"]
            except (ValueError, KeyError, TypeError):
                error = raw.decode(errors="replace").strip() or e.reason
            raise ServerError(e.code, error) from None


def _quote(name: str) -> str:
    return urllib.parse.quote(name, safe="")
