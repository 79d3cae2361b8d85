"""``probgrasp serve``: grasp sessions over HTTP/JSON, with the engines kept warm.

A robot program (in any language, in another process) drives :class:`~probgrasp.session.GraspSession`
through a long-running service (Starlette on uvicorn): the engines are built and compiled once per
(scenario, engine, particles, plugins) in this process (:func:`probgrasp.inference.session.built_engine`)
and open sessions stay in memory, so a step costs the inference and the cheap durable commit
(:mod:`probgrasp.session`), not imports and compilation.  Endpoints (``docs/serve.md``)::

    GET  /health                      200 {"status": "ok", "sessions_open", "engines_built"}
    POST /sessions                    201 what `probgrasp session new` prints
    GET  /sessions                    200 {"sessions": [names]}
    GET  /sessions/{name}             200 what `probgrasp session show` prints
    POST /sessions/{name}/plan        200 the line `probgrasp session plan` prints
    POST /sessions/{name}/observe     200 the line `probgrasp session observe` prints

Errors are ``{"error": "<field>: <what is wrong>"}`` from the validators the CLI uses: 400 a bad
body, 401 a missing or wrong token, 404 an unknown session or path, 409 a busy session (a request
on it in flight here, or a command holding its lock) or a name already taken, 413 a body over
:data:`MAX_BODY` bytes, 422 a step the session's state refuses (no plan to observe, stopped,
full, an unreadable session).  A 500 is a bug, never a user's mistake.

Sessions are ``ROOT/<name>`` in the on-disk format of ``probgrasp session`` (``session show`` and
``report`` read them; a restarted server resumes them, and a session changed on disk by another
process is reloaded).  Each step runs in a worker thread holding the session's lock (a
``threading.Lock`` here, the directory's ``flock`` for other processes), so different sessions
step concurrently and a second request on the same one is a 409 at once.
"""

from __future__ import annotations

import hmac
import json
import math
import os
import re
import threading
from pathlib import Path

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException
from starlette.requests import Request
from starlette.responses import JSONResponse
from starlette.routing import Route

from probgrasp.inference.contract import EngineContractError
from probgrasp.inference.engines import available_engines
from probgrasp.inference.errors import SessionError
from probgrasp.inference.session import built_engine
from probgrasp.memory import memory_shortfall
from probgrasp.models import MeasurementError, ScenarioError, get_model, load_scenario
from probgrasp.models.recorded import parse_flag
from probgrasp.models.scenario import PARTICLE_FIELDS, builtin_scenarios
from probgrasp.plugins import PluginError, load_recorded_plugins
from probgrasp.rundir import RunDir, RunDirError
from probgrasp.session import GraspSession, SessionBusy, observe_line, plan_line, show_session

__all__ = ["SessionServer", "ServeError", "MAX_BODY", "NAME_PATTERN"]

MAX_BODY = 64 * 1024  # bytes: a request body is a few numbers
NAME_PATTERN = r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}"  # one path component of ROOT, never '..'
_NAME = re.compile(NAME_PATTERN)
_NEW_FIELDS = ("name", "scenario", "engine", "seed", "particles", "plugins")
_OBSERVE_FIELDS = ("d1", "d2", "touched1", "touched2", "stable", "grasp", "force")
# a scenario field a replace() names -> the body field that set it
_SCENARIO_FIELD = dict.fromkeys(PARTICLE_FIELDS, "particles")


class ServeError(Exception):
    """A request refused: the HTTP ``status`` and the one-line ``error`` (``<field>: <what>``)."""

    def __init__(self, status: int, error: str):
        super().__init__(error)
        self.status, self.error = status, error


def _number(body: dict, field: str, *, required=True):
    v = body.get(field)
    if v is None and not required:
        return None
    if v is None:
        raise ServeError(400, f"{field}: missing")
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ServeError(400, f"{field}: expected a number, got {json.dumps(v)}")
    if not math.isfinite(v):
        raise ServeError(400, f"{field}: must be finite, got {v}")
    return float(v)


def _integer(body: dict, field: str):
    v = body.get(field)
    if v is not None and (isinstance(v, bool) or not isinstance(v, int)):
        raise ServeError(400, f"{field}: expected an integer, got {json.dumps(v)}")
    return v


def _flag(body: dict, field: str, default):
    v = body.get(field, default)
    if v is None:
        return None
    try:
        return parse_flag(v, field)
    except ValueError as e:
        raise ServeError(400, f"{field}: {e}") from None


def _only(body: dict, fields) -> dict:
    unknown = [k for k in body if k not in fields]
    if unknown:
        raise ServeError(400, f"{unknown[0]}: unknown field (expected {', '.join(fields)})")
    return body


class _Open:
    """A session open in this process and the identity of the ``session.json`` it was read from."""

    def __init__(self, session: GraspSession, ident):
        self.session, self.ident = session, ident


class SessionServer:
    """The service's state: ``root`` (the sessions' directory), the bearer ``token`` (None: no
    check), the ``plugins`` loaded at start (their records), the open sessions and their locks."""

    def __init__(self, root, *, token: str | None = None, plugins=()):
        self.root = Path(root)
        self.token = None if token is None else token.encode()
        self.plugins = list(plugins)
        self._open: dict[str, _Open] = {}
        self._locks: dict[str, threading.Lock] = {}
        self._guard = threading.Lock()
        # NumPyro's handler stack is process-global: whatever may trace a model (building,
        # loading, creating, the first step of a kind for an engine) runs under this lock, alone
        self._cold = threading.Lock()
        self._warm: set[tuple] = set()  # (step kind, engine, from the prior): compiled already

    # -- names and directories ---------------------------------------------------------------
    def directory(self, name: str) -> Path:
        """``ROOT/<name>`` for a plain name (:data:`NAME_PATTERN`), never outside ROOT."""
        if not isinstance(name, str) or not _NAME.fullmatch(name) or name in (".", ".."):
            raise ServeError(400, f"name: {json.dumps(name)} is not a session name (letters, digits, "
                                  "'.', '_', '-'; at most 100; not starting with '.', '_' or '-')")
        try:
            return RunDir(self.root).inside(self.root / name)
        except RunDirError:
            raise ServeError(400, f"name: {name!r} leads outside the server's root") from None

    def _existing(self, name: str) -> Path:
        d = self.directory(name)
        if not RunDir(d).session_file.is_file():
            raise ServeError(404, f"session {name}: no such session")
        return d

    def names(self) -> list[str]:
        return sorted(p.name for p in self.root.iterdir()
                      if _NAME.fullmatch(p.name) and RunDir(p).session_file.is_file())

    # -- the steps (run in a worker thread) ----------------------------------------------------
    def _locked(self, name: str, kind: str, step):
        """Run ``step(open_session)`` holding the session's locks; 409 at once when busy.  The
        first ``kind`` of step of an engine from the prior and from a later belief (the two
        shapes its functions compile for) runs alone; after that, steps run concurrently."""
        with self._guard:
            lock = self._locks.setdefault(name, threading.Lock())
        if not lock.acquire(blocking=False):
            raise ServeError(409, f"session {name}: busy: another request on it is running; try again "
                                  "when it ends")
        try:
            d = self._existing(name)
            with RunDir(d).lock():
                opened = self._session(name, d)
                s = opened.session
                variant, before = (kind, id(s.engine), s.n_attempts == 0), (s.n_attempts, s.pending_plan)
                try:
                    if variant in self._warm:
                        out = step(s)
                    else:
                        with self._cold:
                            out = step(s)
                        self._warm.add(variant)
                except BaseException:
                    if (s.n_attempts, s.pending_plan) != before:  # changed, maybe not committed
                        self._open.pop(name, None)  # the next request reads it from disk again
                    raise
                opened.ident = _ident(RunDir(d).session_file)  # our own commit: still current
                return out
        except SessionBusy as e:
            raise ServeError(409, str(e)) from None
        except RunDirError as e:  # RunDirBusy: a command holds the directory's flock
            raise ServeError(409 if "busy" in str(e) else 422, f"session {e}") from None
        finally:
            lock.release()

    def _session(self, name: str, d: Path) -> _Open:
        """The open session, reloaded when ``session.json`` changed since (another process)."""
        ident = _ident(RunDir(d).session_file)
        opened = self._open.get(name)
        if opened is None or opened.ident != ident:
            with self._cold:
                load_recorded_plugins(d)  # a changed plugin file is refused (PluginError)
                opened = self._open[name] = _Open(GraspSession.load(d), ident)
        return opened

    def create(self, body: dict) -> dict:
        _only(body, _NEW_FIELDS)
        name = body.get("name")
        if name is None:
            raise ServeError(400, "name: missing")
        d = self.directory(name)
        scenario = body.get("scenario", "paper")
        engine = body.get("engine", "smc")
        seed, particles = _integer(body, "seed"), _integer(body, "particles")
        if seed is not None and not 0 <= seed < 2**32:
            raise ServeError(400, f"seed: must be in [0, 2**32), got {seed}")
        if not isinstance(engine, str) or engine not in available_engines():
            raise ServeError(400, f"engine: expected one of {', '.join(available_engines())}, got "
                                  f"{json.dumps(engine)}")
        sc = self._scenario(scenario, particles)
        plugins = self._plugins(body.get("plugins"))
        with self._cold:
            self._build(engine, sc)
        with self._guard:
            lock = self._locks.setdefault(name, threading.Lock())
        if not lock.acquire(blocking=False):
            raise ServeError(409, f"session {name}: busy: another request on it is running")
        try:
            if d.exists():
                raise ServeError(409, f"name: session {name!r} already exists")
            seed = sc.seed if seed is None else seed  # the session's, not the scenario's: one engine
            with self._cold:
                s = GraspSession.create(d, sc, engine, seed=seed, plugins=plugins)
            self._open[name] = _Open(s, _ident(RunDir(d).session_file))
        finally:
            lock.release()
        return {**s.header(), "session": name}

    def _build(self, engine: str, sc):
        """The warm engine of (scenario, engine), refused when it does not fit the model or memory."""
        try:
            built = built_engine(engine, get_model(sc.model), sc)
        except EngineContractError as e:
            raise ServeError(400, f"engine: {e}") from None
        except ValueError as e:
            raise ServeError(400, f"engine: {engine}: {e}") from None
        why = memory_shortfall(sc, [(engine, built, {})])
        if why is not None:
            raise ServeError(400, f"particles: {why}")

    def _scenario(self, scenario, particles):
        if not isinstance(scenario, str):
            raise ServeError(400, f"scenario: expected a shipped name or a .toml file in the server's "
                                  f"root, got {json.dumps(scenario)}")
        if scenario not in builtin_scenarios():  # a file: only inside ROOT
            try:
                scenario = str(RunDir(self.root).inside(self.root / scenario))
            except RunDirError:
                raise ServeError(400, f"scenario: {scenario!r} is outside the server's root") from None
            if not scenario.endswith(".toml"):
                raise ServeError(400, f"scenario: {Path(scenario).name!r}: not a shipped name "
                                      f"({', '.join(builtin_scenarios())}) or a .toml file")
        changes = {}
        if particles is not None:
            changes.update(dict.fromkeys(PARTICLE_FIELDS, particles))
        try:
            sc = load_scenario(scenario)
            return sc.replace(**changes) if changes else sc
        except ScenarioError as e:
            field, _, what = str(e).partition(":")
            if field == "scenario":
                raise ServeError(400, str(e).replace(str(self.root) + os.sep, "")) from None
            where = _SCENARIO_FIELD.get(field, f"scenario: {field}")
            raise ServeError(400, f"{where}: {what.strip()}") from None

    def _plugins(self, asked) -> list[dict]:
        """The server's plugins a new session records: all (default) or those named."""
        if asked is None:
            return self.plugins
        if not isinstance(asked, list) or not all(isinstance(a, str) for a in asked):
            raise ServeError(400, f"plugins: expected a list of names, got {json.dumps(asked)}")
        known = {k: r for r in self.plugins for k in (r["spec"], r["module"])}
        for a in asked:
            if a not in known:
                raise ServeError(400, f"plugins: {a!r} is not loaded by this server (start it with "
                                      "--plugin; a request never loads code)")
        return list({known[a]["module"]: known[a] for a in asked}.values())

    def show(self, name: str) -> dict:
        d = self._existing(name)
        return {**show_session(d), "session": name}

    def plan(self, name: str, body: dict) -> dict:
        _only(body, ())
        return self._locked(name, "plan", lambda s: plan_line(s.plan()))

    def observe(self, name: str, body: dict) -> dict:
        _only(body, _OBSERVE_FIELDS)
        d1, d2 = _number(body, "d1"), _number(body, "d2")
        for field, v in (("d1", d1), ("d2", d2)):
            if v < 0:
                raise ServeError(400, f"{field}: a distance must be >= 0, got {v:g}")
        t1, t2 = _flag(body, "touched1", True), _flag(body, "touched2", True)
        stable = _flag(body, "stable", None)
        grasp = body.get("grasp")
        if grasp is not None:
            if not (isinstance(grasp, list) and len(grasp) == 3):
                raise ServeError(400, f"grasp: expected [x, y, theta], got {json.dumps(grasp)}")
            grasp = [_number({"grasp": g}, "grasp") for g in grasp]
        force = body.get("force", False)
        if not isinstance(force, bool):
            raise ServeError(400, f"force: expected true or false, got {json.dumps(force)}")

        def step(s: GraspSession) -> dict:
            row = s.observe(d1, d2, touched1=t1, touched2=t2, stable=None if stable is None else int(stable),
                            grasp=grasp, force=force)
            return observe_line(s, row)

        return self._locked(name, "observe", step)

    def health(self) -> dict:
        return {"status": "ok", "root": str(self.root), "sessions_open": len(self._open),
                "engines_built": built_engine.cache_info().currsize}

    # -- HTTP ----------------------------------------------------------------------------------
    def app(self) -> Starlette:
        """The ASGI application (token check, size-limited JSON bodies, errors as JSON)."""
        async def call(request: Request, fn, *args, body=False, status=200):
            if body:
                args = (*args, await _json_body(request))
            return JSONResponse(await run_in_threadpool(fn, *args), status_code=status)

        async def health(request):
            return JSONResponse(self.health())

        async def sessions(request):
            if request.method == "POST":
                return await call(request, self.create, body=True, status=201)
            return await call(request, lambda: {"sessions": self.names()})

        async def one(request):
            return await call(request, self.show, request.path_params["name"])

        async def plan(request):
            return await call(request, self.plan, request.path_params["name"], body=True)

        async def observe(request):
            return await call(request, self.observe, request.path_params["name"], body=True)

        async def refused(request, e: ServeError):
            return JSONResponse({"error": e.error}, status_code=e.status)

        async def http_error(request, e: HTTPException):
            return JSONResponse({"error": f"{request.method} {request.url.path}: {e.detail}"},
                                status_code=e.status_code)

        async def user_error(request, e: Exception):
            status = 422 if isinstance(e, (SessionError, PluginError)) else 400
            return JSONResponse({"error": str(e).splitlines()[0]}, status_code=status)

        routes = [Route("/health", health, methods=["GET"]),
                  Route("/sessions", sessions, methods=["GET", "POST"]),
                  Route("/sessions/{name}", one, methods=["GET"]),
                  Route("/sessions/{name}/plan", plan, methods=["POST"]),
                  Route("/sessions/{name}/observe", observe, methods=["POST"])]
        handlers = {ServeError: refused, HTTPException: http_error, MeasurementError: user_error,
                    SessionError: user_error, PluginError: user_error, RunDirError: user_error}
        app = Starlette(routes=routes, exception_handlers=handlers)
        return _BearerToken(app, self.token) if self.token is not None else app


def _ident(path: Path):
    st = path.stat()
    return st.st_ino, st.st_size, st.st_mtime_ns


async def _json_body(request: Request) -> dict:
    """The request's JSON object (an empty body: ``{}``), at most :data:`MAX_BODY` bytes."""
    size = request.headers.get("content-length")
    if size is not None and (not size.isdigit() or int(size) > MAX_BODY):
        raise ServeError(413, f"body: larger than {MAX_BODY} bytes")
    chunks, n = [], 0
    async for chunk in request.stream():
        n += len(chunk)
        if n > MAX_BODY:
            raise ServeError(413, f"body: larger than {MAX_BODY} bytes")
        chunks.append(chunk)
    raw = b"".join(chunks)
    if not raw.strip():
        return {}
    try:
        body = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ServeError(400, f"body: not JSON ({e})") from None
    if not isinstance(body, dict):
        raise ServeError(400, "body: expected a JSON object")
    return body


class _BearerToken:
    """ASGI middleware: every request needs ``Authorization: Bearer TOKEN`` (constant-time check)."""

    def __init__(self, app, token: bytes):
        self.app, self.expected = app, b"Bearer " + token

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http":
            given = dict(scope["headers"]).get(b"authorization", b"")
            if not hmac.compare_digest(given, self.expected):
                response = JSONResponse({"error": "authorization: missing or wrong bearer token"},
                                        status_code=401, headers={"WWW-Authenticate": "Bearer"})
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)
