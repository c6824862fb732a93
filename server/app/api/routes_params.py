"""The parameter model over REST: read it whole, change any part of it."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Body, Depends

from server.app.api.deps import get_session, require_operator
from server.app.session import Session
from server.core.params import Params

router = APIRouter(prefix="/api", tags=["params"])


@router.get("/params", response_model=Params)
def get_params(session: Session = Depends(get_session)) -> Params:
    """Every parameter in force (EKF, laser, navigation, robot, landmarks)."""
    return session.params


@router.patch("/params", response_model=Params, dependencies=[Depends(require_operator)])
def patch_params(
    changes: dict[str, Any] = Body(
        ...,
        examples=[
            {"ekf": {"r_theta": 0.02, "mode": "thesis"}, "navigation": {"cruise_speed": 0.3}}
        ],
    ),
    session: Session = Depends(get_session),
) -> Params:
    """A partial update (nested like GET's answer). Any invalid value -> 422 naming the
    field, and nothing is applied."""
    return session.update_params(changes)
