"""Map and trajectory downloads."""

from __future__ import annotations

import io
from typing import Literal

from fastapi import APIRouter, Depends, Query
from fastapi.responses import JSONResponse, PlainTextResponse, Response

from server.app.api.deps import get_session
from server.app.session import Session
from server.io.export import trajectory_text, write_map

router = APIRouter(prefix="/api", tags=["export"])

MEDIA = {
    "ply": "application/octet-stream",
    "pcd": "application/octet-stream",
    "las": "application/vnd.las",
    "csv": "text/csv",
}


@router.get("/map", response_class=Response)
def get_map(
    format: Literal["ply", "pcd", "las", "csv"] = Query("ply"),
    voxel: float | None = Query(
        None, ge=0.001, le=10.0, allow_inf_nan=False, description="voxel size [m], 1 mm to 10 m"
    ),
    session: Session = Depends(get_session),
) -> Response:
    """The point cloud so far: PLY or PCD (binary), LAS 1.4 or CSV; x y z [m] world, scan,
    t [s], range [m]; ``voxel`` down-samples to one point per cube of that size."""
    buf = io.BytesIO()
    try:
        with session.reading() as p:
            write_map(p.map, format, buf, voxel_m=voxel)
    except ValueError as exc:  # e.g. a voxel too small for the map's extent
        return JSONResponse({"error": str(exc)}, status_code=422)
    return Response(
        buf.getvalue(),
        media_type=MEDIA[format],
        headers={"Content-Disposition": f'attachment; filename="map.{format}"'},
    )


@router.get("/trajectory", response_class=PlainTextResponse)
def get_trajectory(
    format: Literal["csv", "tum"] = Query("csv"),
    source: Literal["ekf", "odometry", "northstar"] = Query("ekf"),
    session: Session = Depends(get_session),
) -> PlainTextResponse:
    """A trajectory as CSV (t,x,y,theta) or TUM (t x y z qx qy qz qw)."""
    with session.reading() as p:
        log = {
            "ekf": p.trajectory,
            "odometry": p.odometry_trajectory,
            "northstar": p.northstar_trajectory,
        }[source]
        text = trajectory_text(log.array.copy(), format)
    return PlainTextResponse(text, media_type="text/csv" if format == "csv" else "text/plain")
