"""The REST API's request and response models (its contract and its OpenAPI docs)."""

from __future__ import annotations

from typing import Any, Literal

from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from server.app.retune import RetuneState


class Pose(BaseModel):
    """A pose in the world (start) frame: x, y [m], theta [rad]."""

    x: float
    y: float
    theta: float


class Counts(BaseModel):
    """What the map holds."""

    scans: int
    points: int
    walls: int
    corners: int
    headings_accepted: int = 0
    headings_rejected: int = 0
    scans_static: int = 0  # scans that added no points: standing still, nothing changed


class Device(BaseModel):
    """One device's health: ``critical`` devices (the robot) fault the session when lost,
    the others are flagged; ``dropped`` counts its malformed answers or frames."""

    ok: bool
    detail: str
    critical: bool = True
    dropped: int = 0


class NavTransition(BaseModel):
    """One change of the navigator's state: event time [s], from, to, why."""

    model_config = ConfigDict(populate_by_name=True)
    t: float
    from_: str = Field(alias="from")
    to: str
    reason: str


class Navigation(BaseModel):
    """The navigator: its state, whether it finished its route (``done``: it stopped back
    at the start), the distance driven since the start [m] and its last transitions."""

    state: str
    done: bool
    distance_m: float
    transitions: list[NavTransition]
    transition_count: int


class Retune(BaseModel):
    """The last whole-history re-tune (:mod:`server.app.retune`): ``state`` idle, running,
    done, cancelled or failed; ``progress`` 0..1 (events re-run / events in the history);
    ``events`` re-run so far; ``seconds`` it has taken; ``swap_ms`` the swap held the
    session's lock [ms]; ``error`` when it failed; ``runs`` started and runs ``cancelled``
    (by a newer change, a rewind or the end) since the start."""

    state: RetuneState
    progress: float
    events: int
    seconds: float
    swap_ms: float
    error: str | None
    runs: int
    cancelled: int


class SmootherStatus(BaseModel):
    """The smoother while it runs (:mod:`server.core.estimation.smoother`): its keyframes,
    iSAM2 ``updates``, ``loop_closures``, the along-track ``edges`` (surfaces crossing the
    scan plane, :mod:`server.core.estimation.smoother_edges`) and the observations of one
    seen again (``edges_seen_again``: each ties two passes along the track), and the
    updates gtsam refused as ill-posed
    (``failed_updates``; their ``dropped_factors`` source factors were left out and
    mapping went on; ``last_failure`` is gtsam's message) and iSAM2's ``factorization``
    (``CHOLESKY``, or ``QR`` for the rest of the run once Cholesky refused to rebuild the
    factors that stood)."""

    keyframes: int
    updates: int
    loop_closures: int
    edges: int
    edges_seen_again: int
    failed_updates: int
    dropped_factors: int
    last_failure: str | None
    factorization: Literal["CHOLESKY", "QR"]


class Status(BaseModel):
    """``GET /api/status``."""

    state: str
    mode: str | None
    navigator: str
    navigation: Navigation
    fault: str | None
    source: str
    time_s: float
    pose: Pose
    odometry_pose: Pose | None
    northstar_pose: Pose | None
    counts: Counts
    ir_m: list[float] | None
    bumper: bool | None
    battery_v: float | None
    command: list[float]
    rates_hz: dict[str, float]
    devices: dict[str, Device]
    degraded: list[str] = []
    retune: Retune
    smoother: SmootherStatus | None = None


class StartRequest(BaseModel):
    """``POST /api/session/start``."""

    model_config = ConfigDict(extra="forbid")
    mode: Literal["autonomous", "manual"] = "autonomous"


class DriveRequest(BaseModel):
    """``POST /api/drive``: m/s, m/s, rad/s in the robot frame; clamped to the limits.

    Strict: JSON numbers only (no "0.1" strings, no booleans), finite, within +-10 m/s and
    +-100 rad/s before the clamp to the navigation limits."""

    model_config = ConfigDict(extra="forbid", strict=True)
    vx: float = Field(default=0.0, ge=-10.0, le=10.0, allow_inf_nan=False)
    vy: float = Field(default=0.0, ge=-10.0, le=10.0, allow_inf_nan=False)
    omega: float = Field(default=0.0, ge=-100.0, le=100.0, allow_inf_nan=False)


class DriveResponse(BaseModel):
    """The velocity actually commanded after clamping."""

    vx: float
    vy: float
    omega: float


class Message(BaseModel):
    """A plain acknowledgement."""

    message: str


class FieldError(BaseModel):
    """One invalid input: ``field`` is its dotted path (``laser.min_range_m``), empty when
    the error is not about one field."""

    field: str
    message: str


class ErrorBody(BaseModel):
    """Every error the API returns (4xx and 5xx): what went wrong, and each field at fault
    (empty when none is)."""

    error: str
    fields: list[FieldError] = []


def error_response(
    status: int, error: str, fields: list[dict[str, str]] | None = None, **kw: Any
) -> JSONResponse:
    """A JSON answer in the one error shape (:class:`ErrorBody`); ``kw`` go to the
    response (e.g. ``headers``). Every route and handler answers errors with it."""
    return JSONResponse({"error": error, "fields": fields or []}, status_code=status, **kw)
