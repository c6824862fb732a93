"""Walls, corners and the ceiling height detected in the map."""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter, Depends, Query

from server.app.api.deps import get_session
from server.app.session import Session
from server.core.landmarks.detection import to_geojson, to_json

router = APIRouter(prefix="/api", tags=["landmarks"])


@router.get("/landmarks")
def get_landmarks(
    format: Literal["json", "geojson"] = Query("json"),
    session: Session = Depends(get_session),
) -> dict[str, Any]:
    """The landmarks with the parameters in force (``params.landmarks``): walls as
    segments with their line fit and covariance, corners with their uncertainty, the
    ceiling height. ``?format=geojson``: a FeatureCollection in the map's metric frame."""
    found = session.landmarks()  # detected outside the session's lock; waited for: never None
    return to_geojson(found) if format == "geojson" else to_json(found)
