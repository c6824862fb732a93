"""Recording toggle: start and stop an MCAP recording of the session, list recordings."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from pydantic import BaseModel, ConfigDict, Field

from server.app.api.deps import require_operator
from server.app.recordings import RecordingManager

router = APIRouter(prefix="/api/recordings", tags=["recordings"])
mutating = [Depends(require_operator)]


class StartRecording(BaseModel):
    """``name``: a file name in the recordings folder (``.mcap`` added); none: date-time."""

    model_config = ConfigDict(extra="forbid")
    name: str | None = Field(default=None, min_length=1, max_length=105)


class RecordingState(BaseModel):
    """The recording in progress (``recording`` false when none), or the one just stopped."""

    recording: bool
    name: str | None = None
    path: str | None = None
    started_utc: str | None = None
    events: int | None = None
    truth: int | None = None
    chunks: int | None = None
    dropped: int | None = None
    bytes: int | None = None
    by_topic: dict[str, int] | None = None


class RecordingFile(BaseModel):
    """One recording in the folder."""

    name: str
    bytes: int
    modified_utc: str


class RecordingList(BaseModel):
    """The recording in progress and the files in the recordings folder, newest first."""

    current: RecordingState
    directory: str
    recordings: list[RecordingFile]


def get_recordings(request: Request) -> RecordingManager:
    """The app's recording manager."""
    return request.app.state.recordings


@router.post("/start", response_model=RecordingState, dependencies=mutating)
def start(
    body: StartRecording | None = None,
    manager: RecordingManager = Depends(get_recordings),
) -> dict:
    """Start recording every pipeline event to ``recordings/<name>.mcap`` (409 if one runs)."""
    return manager.start(body.name if body else None)


@router.post("/stop", response_model=RecordingState, dependencies=mutating)
def stop(manager: RecordingManager = Depends(get_recordings)) -> dict:
    """Stop and close the recording (409 if none runs); returns its final counts."""
    return manager.stop()


@router.get("", response_model=RecordingList)
def list_recordings(manager: RecordingManager = Depends(get_recordings)) -> dict:
    """The recording in progress and the recordings in the folder."""
    return {
        "current": manager.info(),
        "directory": str(manager.directory),
        "recordings": manager.list(),
    }
