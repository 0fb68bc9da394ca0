"""The daemon's HTTP API and operator page (FastAPI), over a ``StationService``.

    GET  /api/status                station state, probe, devices, current run, last result
    GET  /api/procedures            what can be started
    POST /api/runs                  start a procedure → 202 {"run_id": …}        (token)
    GET  /api/runs                  the records, newest first (?serial=&verdict=&limit=)
    GET  /api/runs/{id}             a run record (run.json)
    GET  /api/runs/{id}/report      its HTML report (an EOL's: its calibration certificate)
    GET  /api/runs/{id}/certificate.pdf   the certificate as PDF
    POST /api/runs/{id}/abort       abort the active run → 202 (?by, reason)     (token)
    POST /api/runs/{id}/release     release a held certificate: the signer's own credential
    POST /api/runs/{id}/withdraw    withdraw a certificate: a quality account's signature
    POST /api/runs/{id}/clear-suspect   clear a calibration under review: the same
    POST /api/operator              a machine names the operator at the station  (token)
    POST /api/session               sign in (badge or user name, credential) → session cookie
    GET  /api/session               who this browser is signed in as
    POST /api/session/end           sign out
    POST /api/runs/{id}/prompts/{p} answer the run's question to the operator    (token)
    GET  /api/stats                 trends across units (?since=&serial_prefix=)
    GET  /api/export.csv            the EOL runs as CSV (?what=runs|poses|coefficients&since=…)
    GET  /api/events                server-sent events: the runner's and the daemon's
    GET  /metrics                   the station in the Prometheus text format
    POST /api/sim/probe             --sim only: insert or remove a simulated probe (token)
    GET  /openapi.json              this API, described
    GET  /                          the operator page
    GET  /stats                     the trends page

"(token)": the station token or a signed-in session (rig.daemon.signin), whose roles
decide what it may do. Errors answer ``{"detail": "<what is wrong>"}``: 401 without the
token or a sign-in, 403 not this account's to do, 404 unknown run,
409 busy (naming the active run), no probe, or a probe with a verdict already (``again``),
422 bad request, 503 devices unavailable.
"""

from __future__ import annotations

import contextlib
import dataclasses
import re
from collections.abc import AsyncIterator, Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import Depends, FastAPI, Header, Query, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import (
    FileResponse,
    HTMLResponse,
    JSONResponse,
    Response,
    StreamingResponse,
)
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from starlette.concurrency import run_in_threadpool

import procedures
from calib.fit import METHODS
from rig import __version__
from rig.daemon.auth import token_matches
from rig.daemon.errors import (
    BadRequest,
    DaemonError,
    Forbidden,
    NotFound,
    NotReady,
    Unauthorized,
    Unavailable,
)
from rig.daemon.events import HubFull, sse_stream
from rig.daemon.guard import Guard, allowed_hosts
from rig.daemon.metrics import CONTENT_TYPE as METRICS_CONTENT_TYPE
from rig.daemon.service import StationService
from rig.daemon.signatures import add_routes as add_signature_routes
from rig.daemon.signin import OPERATED, Actor, actor_of, add_routes, session_of
from rig.daemon.stats_page import render as render_stats
from rig.devices import SERIAL_PATTERN
from rig.errors import BadInput, quoted
from rig.records import RUN_ID_PATTERN, export, stats, validate_run_id
from rig.records.stats import pooled_pose_errors
from rig.runner import RUN_STATUSES, RunOptions

STATIC = Path(__file__).parent / "static"
SERIAL_PREFIX = r"^[A-Za-z0-9-]{0,16}$"  # the start of a serial: PR-0001
PAGE_POLICY = (
    "default-src 'self'; img-src 'self' data:; object-src 'none'; base-uri 'none'; "
    "frame-ancestors 'none'"
)
REPORT_POLICY = (
    "default-src 'none'; style-src 'unsafe-inline'; img-src data:; frame-ancestors 'none'"
)
EVENT_ID = re.compile(r"[0-9]{1,18}")  # ASCII digits (str.isdigit takes "²" and "١")
MAX_ERRORS = 20  # validation errors answered per request
MAX_DETAIL = 1000  # characters of an error's detail: whatever it echoes is clipped
BEARER = HTTPBearer(
    auto_error=False, description="The station token (RIG_TOKEN or [daemon] token)."
)


def _serial(value: str | None) -> str | None:
    if value is not None and not SERIAL_PATTERN.fullmatch(value):
        raise ValueError(f"{quoted(value)} is not a probe serial number of the form PR-nnnnnn")
    return value


class StartRun(BaseModel):
    """A procedure to start, with the options `rig run` takes."""

    model_config = ConfigDict(extra="forbid", strict=True)

    procedure: str = Field(description=f"One of: {', '.join(procedures.PROCEDURES)}.")
    serial: str | None = Field(None, description="Refuse any probe but this one (PR-nnnnnn).")
    method: Literal[METHODS] | None = Field(  # type: ignore[valid-type]
        None, description="Calibration method (default: the station config's)."
    )
    parent_run: str | None = Field(
        None, description="fit, verify, write: work on the artifacts of this earlier run."
    )
    offline: bool = Field(False, description="verify: on the saved validation captures.")
    repeat: int | None = Field(
        None, ge=2, le=100, description="gauge: how many times the EOL is repeated."
    )
    requested_by: str | None = Field(
        None, min_length=1, max_length=64,
        description="Who runs it (recorded as the operator; default: the operator "
        "identified at the station, else the API client; required with [operator] "
        "require_identity when nobody is identified).",
    )
    again: bool = Field(
        False, description="eol, write, thermal: run on the probe in the fixture although its "
        "last run in this insertion reached a verdict (pass or fail); refused (409) without it."
    )
    customer: str | None = Field(
        None, min_length=1, max_length=64,
        description="Whose probe it is (or the work order): the certificate names them.",
    )

    @field_validator("procedure")
    @classmethod
    def _known(cls, value: str) -> str:
        if value not in procedures.PROCEDURES:
            known = ", ".join(procedures.PROCEDURES)
            raise ValueError(f"unknown procedure {quoted(value)} (expected one of: {known})")
        return value

    @field_validator("serial")
    @classmethod
    def _serial(cls, value: str | None) -> str | None:
        return _serial(value)

    @field_validator("parent_run")
    @classmethod
    def _run_id(cls, value: str | None) -> str | None:
        if value is not None and not RUN_ID_PATTERN.fullmatch(value):
            raise ValueError(f"run id {quoted(value)} is not of the form YYYYMMDD-HHMMSS-xxxxxx")
        return value

    @field_validator("requested_by", "customer")
    @classmethod
    def _printable(cls, value: str | None) -> str | None:
        if value is not None and not value.isprintable():
            raise ValueError("must be printable text")
        return value

    @model_validator(mode="after")
    def _parent(self) -> StartRun:
        info = procedures.PROCEDURES[self.procedure]
        if info.parent == "required" and self.parent_run is None:
            raise ValueError(f"procedure {self.procedure} works on an earlier run: give parent_run")
        if info.parent == "none" and self.parent_run is not None:
            raise ValueError(f"procedure {self.procedure} does not take an earlier run")
        if self.offline and self.procedure != "verify":
            raise ValueError("offline applies to verify only")
        if (self.repeat is not None) != (self.procedure == "gauge"):
            raise ValueError("repeat (2 … 100) is given with procedure gauge, and only with it")
        return self

    def options(self, operator: tuple[str, str | None]) -> RunOptions:
        return RunOptions(
            self.procedure,
            expected_serial=self.serial,
            method=self.method,
            parent_run=self.parent_run,
            offline=self.offline,
            repeat=self.repeat,
            requested_by=operator[0],
            operator_account=operator[1],
            customer=self.customer,
        )


class Started(BaseModel):
    run_id: str
    procedure: str
    record: str
    report: str


class Answer(BaseModel):
    """The operator's answer to a prompt: one of its choices, or the text it asks for."""

    model_config = ConfigDict(extra="forbid", strict=True)

    answer: str = Field(max_length=200)
    by: str | None = Field(None, min_length=1, max_length=64, description="Who answers.")

    @field_validator("by")
    @classmethod
    def _printable(cls, value: str | None) -> str | None:
        if value is not None and not value.isprintable():
            raise ValueError("must be printable text")
        return value


def _name(value: str | None) -> str | None:
    if value is not None and (not value.isprintable() or not value.strip()):
        raise ValueError("must be printable text, not blank")
    return value


class Abort(BaseModel):
    """Who aborts the run and why (both optional: the operator at the station, "aborted
    from the daemon")."""

    model_config = ConfigDict(extra="forbid", strict=True)

    by: str | None = Field(None, min_length=1, max_length=64)
    reason: str | None = Field(None, min_length=1, max_length=500)

    @field_validator("by", "reason")
    @classmethod
    def _printable(cls, value: str | None) -> str | None:
        return _name(value)


class Operator(BaseModel):
    """The operator at the station: a badge scanned or a name typed (null: signed out)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    name: str | None = Field(..., min_length=1, max_length=64)

    @field_validator("name")
    @classmethod
    def _printable(cls, value: str | None) -> str | None:
        return _name(value)


class SimProbe(BaseModel):
    """Put a probe into the simulated fixture, or take it out."""

    model_config = ConfigDict(extra="forbid", strict=True)

    action: Literal["insert", "remove"]
    serial: str | None = Field(
        None, description="insert: this probe instead of the one there was (PR-nnnnnn)."
    )

    @field_validator("serial")
    @classmethod
    def _serial(cls, value: str | None) -> str | None:
        return _serial(value)


def _message(errors: list[Any]) -> str:
    """FastAPI's validation errors as one line: "body.serial: '../x' is not a …"."""
    parts = []
    for e in errors:
        where = ".".join(str(p) for p in e.get("loc", ()))
        text = str(e.get("msg", "invalid")).removeprefix("Value error, ")
        parts.append(f"{where}: {text}" if where else text)
    return "; ".join(parts)


def _clip(text: str, limit: int = 200) -> str:
    return text if len(text) <= limit else f"{text[:limit]}… ({len(text)} characters)"


def _without_input(error: Mapping[str, Any]) -> dict[str, Any]:
    """A validation error as the client may see it: where, what, why — never the input
    itself (which may be megabytes), and each part clipped."""
    return {
        "loc": [_clip(str(p), 64) if isinstance(p, str) else p for p in error.get("loc", ())][:8],
        "msg": _clip(str(error.get("msg", "invalid"))),
        "type": str(error.get("type", "")),
    }


def create_app(service: StationService, *, listen_host: str | None = None) -> FastAPI:
    """The application over ``service``; its lifespan starts the service (if the caller
    has not) and closes it on shutdown (the run aborted, the devices closed, the lock
    released). Requests pass ``rig.daemon.guard`` first: ``Host`` one of loopback,
    ``listen_host`` (default ``[daemon] host``) and ``[daemon] allowed_hosts``."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await run_in_threadpool(service.start)
        try:
            yield
        finally:
            await run_in_threadpool(service.close)

    app = FastAPI(
        title="rig station daemon",
        version=__version__,
        summary="End-of-line calibration station: status, runs, reports, live events.",
        lifespan=lifespan,
        docs_url=None,  # Swagger UI loads from a CDN; the line has no Internet
        redoc_url=None,
    )
    daemon = service.config.daemon
    app.add_middleware(
        Guard,
        hosts=allowed_hosts(listen_host or daemon.host, daemon.allowed_hosts),
        token=lambda: service.token,
        public_reads=daemon.public_reads,
        reserved_fds=daemon.reserved_fds,
        session=lambda cookie: service.sessions.get(cookie) is not None,
        personal=service.people.personal,
    )

    # The guard checks the token before the body is read; this declares it in the API
    # description (and checks it again).
    def authorized(
        request: Request,
        credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(BEARER)],
    ) -> None:
        if service.token is None or (credentials is None and session_of(request, service)):
            return
        if credentials is not None and actor_of(request, service).person is not None:
            return  # a personal token: its account's roles decide (401 if it is not valid)
        given = None if credentials is None else credentials.credentials
        if not token_matches(given, service.token):
            raise Unauthorized(
                "this request needs the station token: Authorization: Bearer <token>"
                if given is None else "wrong token"
            )

    @app.exception_handler(DaemonError)
    async def _daemon_error(request: Request, exc: DaemonError) -> JSONResponse:
        headers = {"WWW-Authenticate": "Bearer"} if exc.status_code == 401 else {}
        if "retry_after_s" in exc.extra:
            headers["Retry-After"] = str(exc.extra["retry_after_s"])
        if exc.status_code == 503:  # its place at the accept gate goes to the next client
            headers["Connection"] = "close"
        body = {"detail": _clip(str(exc), MAX_DETAIL), **exc.extra}
        return JSONResponse(body, status_code=exc.status_code, headers=headers)

    @app.exception_handler(BadInput)
    async def _bad_input(request: Request, exc: BadInput) -> JSONResponse:
        # where the records are on this machine is not the client's business
        detail = str(exc).replace(str(service.store.root), "<records>")
        return JSONResponse({"detail": _clip(detail, MAX_DETAIL)}, status_code=422)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [_without_input(e) for e in exc.errors()[:MAX_ERRORS]]
        errors = jsonable_encoder(errors, custom_encoder={Exception: str})
        return JSONResponse({"detail": _message(errors), "errors": errors}, status_code=422)

    # ------------------------------------------------------------------ reading

    @app.get("/metrics", summary="The station in the Prometheus text format",
             response_class=Response)
    def metrics() -> Response:
        return Response(service.metrics.render(), media_type=METRICS_CONTENT_TYPE)

    @app.get("/api/status", summary="Station state, probe, devices, current run, last result")
    def status() -> dict[str, Any]:
        return service.status()

    @app.get("/api/procedures", summary="The procedures that can be started")
    def list_procedures() -> list[dict[str, Any]]:
        return [
            {"name": p.name, "summary": p.summary, "stand": p.stand, "probe": p.probe,
             "needs_parent_run": p.parent == "required"}
            for p in procedures.PROCEDURES.values()
        ]

    @app.get("/api/runs", summary="Run records, newest first (as `rig runs list`)")
    def list_runs(
        serial: Annotated[str | None, Query(description="Only this probe (PR-nnnnnn).")] = None,
        verdict: Annotated[
            Literal[RUN_STATUSES] | None, Query(description="Only runs with this outcome.")  # type: ignore[valid-type]
        ] = None,
        limit: Annotated[int, Query(ge=1, le=1000)] = 50,
    ) -> list[dict[str, Any]]:
        rows = service.store.list(serial=serial, status=verdict, limit=limit)
        return [{**dataclasses.asdict(r),
                 "report": f"/api/runs/{r.run_id}/report" if r.report else None} for r in rows]

    @app.get("/api/stats", summary="Trends across units (as `rig runs stats --json`)")
    def get_stats(
        since: Annotated[str | None, Query(description="From this date (UTC) or time.")] = None,
        serial_prefix: Annotated[str | None, Query(pattern=SERIAL_PREFIX)] = None,
    ) -> dict[str, Any]:
        result, _ = service.trends(since, serial_prefix)
        return result.to_dict()

    @app.get("/api/suspects", summary="The recall list: the calibrations a failed check put "
             "under review (as `rig runs suspects --json`)")
    def get_suspects(
        include_cleared: Annotated[bool, Query(alias="all",
                                               description="The cleared ones too.")] = False,
    ) -> list[dict[str, Any]]:
        from rig.records.suspects import listing

        return listing(service.store, include_cleared)

    @app.get("/api/export.csv", summary="The EOL runs as CSV (as `rig runs export`)",
             response_class=Response)
    def export_csv(
        what: Annotated[Literal["runs", "poses", "coefficients"], Query(
            description="One row per run, per validation pose or per coefficient.")] = "runs",
        since: Annotated[str | None, Query(description="From this date (UTC) or time.")] = None,
        serial_prefix: Annotated[str | None, Query(pattern=SERIAL_PREFIX)] = None,
    ) -> Response:
        start = None if not since else stats.since_text(since, "since")
        runs = service.store.eol_runs(start, serial_prefix or None)
        name = f"{service.config.name}-{what}.csv"
        safe = re.sub(r"[^A-Za-z0-9._-]", "_", name)  # the station's name is the user's text
        return Response(export.export(runs, what), media_type="text/csv; charset=utf-8",
                        headers={"Content-Disposition": f'attachment; filename="{safe}"',
                                 "Cache-Control": "no-cache"})

    @app.get("/stats", include_in_schema=False)
    def stats_page(
        since: Annotated[str | None, Query()] = None,
        serial_prefix: Annotated[str | None, Query(pattern=SERIAL_PREFIX)] = None,
    ) -> HTMLResponse:
        result, points = service.trends(since or None, serial_prefix or None)
        pooled = pooled_pose_errors(points)
        page = render_stats(result, service.config.name, pooled, since, serial_prefix)
        return HTMLResponse(page, headers={"Content-Security-Policy": REPORT_POLICY,
                                           "Cache-Control": "no-cache"})

    @app.get("/api/runs/{run_id}", summary="One run record (run.json)")
    def get_run(run_id: str) -> dict[str, Any]:
        return service.record(validate_run_id(run_id))

    @app.get("/api/runs/{run_id}/report", summary="The run's HTML report",
             response_class=FileResponse)
    def get_report(run_id: str) -> FileResponse:
        run_dir = _run_dir(service, validate_run_id(run_id))
        path = run_dir / "report.html"
        if not path.is_file():
            raise NotFound(f"run {run_id} has no report yet (it is written as the run ends)")
        return FileResponse(path, media_type="text/html",
                            headers={"Content-Security-Policy": REPORT_POLICY})

    @app.get("/api/runs/{run_id}/certificate.pdf", summary="The run's certificate as PDF "
             "(printed by Chromium on the station when it has none)",
             response_class=FileResponse)
    def get_certificate(run_id: str) -> FileResponse:
        from rig.report import certificate_pdf

        run_dir = _run_dir(service, validate_run_id(run_id))
        record = service.record(run_id)
        if record.get("status") == "running":
            raise NotFound(f"run {run_id} has no certificate yet (it is written as the run ends)")
        path = certificate_pdf(run_dir, record, service.config.quality.pdf)
        return FileResponse(path, media_type="application/pdf",
                            filename=f"certificate-{run_id}.pdf")

    @app.get("/api/events", summary="Server-sent events: runner progress and station state",
             response_class=StreamingResponse)
    async def events(
        last_event_id: Annotated[str | None, Header()] = None,
    ) -> StreamingResponse:
        last = None
        if last_event_id is not None:
            if not EVENT_ID.fullmatch(last_event_id):
                raise BadRequest("Last-Event-ID: expected the number of an event this daemon sent")
            last = int(last_event_id)
        try:  # subscribed before the answer: a client over the bound gets a 503, not a stream
            subscribed = service.hub.subscribe(last)
        except HubFull:
            raise Unavailable(
                f"the daemon serves at most {service.hub.max_subscribers} event streams at "
                "once ([daemon] max_event_clients); try again later",
                retry_after_s=5,
            ) from None
        stream = sse_stream(
            service.hub, service.status, last, service.config.daemon.sse_keepalive_s,
            subscribed,
        )
        return StreamingResponse(
            stream,
            media_type="text/event-stream",
            headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
        )

    # ------------------------------------------------------------------ changing

    @app.post("/api/runs", status_code=202, dependencies=[Depends(authorized)],
              summary="Start a procedure (eol or any single one); one run at a time")
    def start_run(body: StartRun, request: Request) -> Started:
        actor = _acting(service, request, body.requested_by)
        if actor.person is not None:
            actor.require("operate" if body.procedure in OPERATED else "procedures",
                          f"start {body.procedure}")
        who = _person(service, actor, body.requested_by, request)
        run_id = service.start_run(body.options(who), again=body.again)
        return Started(run_id=run_id, procedure=body.procedure, record=f"/api/runs/{run_id}",
                       report=f"/api/runs/{run_id}/report")

    @app.post("/api/runs/{run_id}/abort", status_code=202, dependencies=[Depends(authorized)],
              summary="Abort the active run: the stand stops, the run is recorded as aborted")
    def abort_run(run_id: str, request: Request, body: Abort | None = None) -> dict[str, str]:
        body = body or Abort()
        actor = _acting(service, request, body.by)
        actor.require("operate", "abort a run")
        try:  # an abort is never refused for want of a name: the client is named instead
            by, account = _person(service, actor, body.by, request)
        except NotReady:
            by, account = f"API client {request.client.host if request.client else '?'}", None
        return {"run_id": service.abort(validate_run_id(run_id), by, body.reason, account),
                "status": "aborting", "by": by}

    @app.post("/api/operator", dependencies=[Depends(authorized)],
              summary="A machine names the operator at the station (a badge or a name; null: "
              "nobody); with accounts, one of theirs")
    def identify(body: Operator, request: Request) -> dict[str, Any]:
        if actor_of(request, service).person is not None:
            raise Forbidden("a person acts in their own name: signed in at the page (sign "
                            "out first) or by a personal token, nobody names the operator")
        return service.people.identify(body.name)

    @app.post("/api/runs/{run_id}/prompts/{prompt_id}", dependencies=[Depends(authorized)],
              summary="Answer the question the active run asks the operator")
    def answer_prompt(
        run_id: str, prompt_id: str, body: Answer, request: Request
    ) -> dict[str, str]:
        actor = _acting(service, request, body.by)
        actor.require("operate", "answer the run's questions")
        by, account = _person(service, actor, body.by, request)
        answer = service.answer(validate_run_id(run_id), prompt_id, body.answer, by, account)
        return {"run_id": run_id, "prompt_id": prompt_id, "answer": answer, "by": by}

    @app.post("/api/sim/probe", dependencies=[Depends(authorized)],
              summary="--sim only: insert or remove the simulated probe")
    def sim_probe(body: SimProbe, request: Request) -> dict[str, Any]:
        actor_of(request, service).require("operate", "use the simulated fixture")
        return service.sim_probe(body.action, body.serial)

    add_routes(app, service)  # sign in and out
    add_signature_routes(app, service)  # release, withdraw, clear-suspect

    # ------------------------------------------------------------------ the page

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(STATIC / "index.html", media_type="text/html",
                            headers={"Content-Security-Policy": PAGE_POLICY,
                                     "Cache-Control": "no-cache"})

    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    return app


def _acting(service: StationService, request: Request, named: str | None) -> Actor:
    """Who a change acts for; a signed-in person acts in their own name only."""
    actor = actor_of(request, service)
    if actor.person is not None and named is not None and \
            service.people.named(named)[1] != actor.account:
        raise Forbidden(f"you are {actor.name} ({actor.account}): you act in your own name "
                        "only")
    return actor


def _person(service: StationService, actor: Actor, named: str | None, request: Request
            ) -> tuple[str, str | None]:
    """The person (name, account) a change is recorded with."""
    if actor.person is not None:
        return actor.person.name, actor.person.id
    client = request.client.host if request.client else "unknown"
    return service.people.who(named, client)


def _run_dir(service: StationService, run_id: str) -> Path:
    """The run's directory from the index, refused if it would lie outside the records."""
    try:
        run_dir = service.store.find(run_id)
    except BadInput:
        raise NotFound(f"no run {run_id}") from None  # the records' path is not for clients
    if not run_dir.resolve().is_relative_to(service.store.root.resolve()):
        raise NotFound(f"run {run_id}: its index entry points outside the records")
    return run_dir
