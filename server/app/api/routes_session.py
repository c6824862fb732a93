"""Session control: status, start, stop, e-stop reset and manual driving."""

from __future__ import annotations

import anyio
import anyio.to_thread
from fastapi import APIRouter, Depends, Request

from server.app.api.deps import get_session, require_operator
from server.app.api.models import DriveRequest, DriveResponse, Message, StartRequest, Status
from server.app.session import Session

router = APIRouter(prefix="/api", tags=["session"])
mutating = [Depends(require_operator)]


@router.get("/status", response_model=Status)
def status(session: Session = Depends(get_session)) -> dict:
    """State, poses (EKF, odometry, NorthStar), counts and device health."""
    return session.status()


@router.post("/session/start", response_model=Message, dependencies=mutating)
def start(body: StartRequest, session: Session = Depends(get_session)) -> Message:
    """Start driving autonomously or hand the robot to the operator (manual)."""
    session.start_run(body.mode)
    return Message(message=f"running ({body.mode})")


@router.post("/session/stop", response_model=Message)
def stop(session: Session = Depends(get_session)) -> Message:
    """Stop driving: zero velocity at once. Open to every client, as the viewer's Stop:
    stopping the robot never needs the token."""
    session.stop_run()
    return Message(message="stopped")


@router.post("/session/reset-estop", response_model=Message, dependencies=mutating)
def reset_estop(session: Session = Depends(get_session)) -> Message:
    """Clear an e-stop once the bumper is free."""
    session.reset_estop()
    return Message(message="e-stop reset")


#: Worker threads reserved for drive commands: a refresh never waits behind the readers
#: that fill the shared pool (the dead-man drops a command not refreshed within 0.5 s).
DRIVE_THREADS = 4


@router.post("/drive", response_model=DriveResponse, dependencies=mutating)
async def drive(
    body: DriveRequest, request: Request, session: Session = Depends(get_session)
) -> DriveResponse:
    """Manual velocity, clamped to the robot's limits, held at most the dead-man timeout
    (0.5 s by default) unless refreshed."""
    state = request.app.state
    if getattr(state, "drive_limiter", None) is None:  # made in the loop that serves it
        state.drive_limiter = anyio.CapacityLimiter(DRIVE_THREADS)
    vx, vy, omega = await anyio.to_thread.run_sync(
        session.drive, body.vx, body.vy, body.omega, limiter=state.drive_limiter
    )
    return DriveResponse(vx=vx, vy=vy, omega=omega)
