"""Map and trajectory downloads."""

from __future__ import annotations

import io
from typing import Literal

from fastapi import APIRouter, Depends, Query
from fastapi.responses import PlainTextResponse, Response

from server.app.api.deps import get_session
from server.app.api.models import error_response
from server.app.session import Session
from server.io.export import (
    DOWNLOAD_NAMES,
    GRID_FORMAT,
    MEDIA_TYPES,
    MapSnapshot,
    trajectory_text,
    write_map,
)
from server.io.occupancy_grid import RESOLUTION_M, Z_MAX_M, Z_MIN_M, grid_zip

router = APIRouter(prefix="/api", tags=["export"])


@router.get("/map", response_class=Response)
def get_map(
    format: Literal["ply", "pcd", "las", "csv", "grid"] = Query("ply"),
    voxel: float | None = Query(
        None, ge=0.001, le=10.0, allow_inf_nan=False, description="voxel size [m], 1 mm to 10 m"
    ),
    z_min: float = Query(Z_MIN_M, ge=-5.0, le=10.0, allow_inf_nan=False, description="grid [m]"),
    z_max: float = Query(Z_MAX_M, ge=-5.0, le=10.0, allow_inf_nan=False, description="grid [m]"),
    resolution: float = Query(
        RESOLUTION_M, ge=0.005, le=5.0, allow_inf_nan=False, description="grid cell size [m]"
    ),
    session: Session = Depends(get_session),
) -> Response:
    """The point cloud so far: PLY or PCD (binary), LAS 1.4 or CSV; x y z [m] world, scan,
    t [s], range [m]; ``voxel`` down-samples to one point per cube of that size.
    ``grid``: a zip of map.pgm + map.yaml (Nav2 map_server) of the height band
    [z_min, z_max] [m] at ``resolution`` [m]."""
    buf = io.BytesIO()
    try:
        if format == GRID_FORMAT:
            with session.reading() as p:
                snapshot = MapSnapshot.of(p, with_landmarks=False)
            buf.write(grid_zip(snapshot.grid(z_min, z_max, resolution)))
        else:
            with session.reading() as p:
                write_map(p.map, format, buf, voxel_m=voxel)
    except ValueError as exc:  # e.g. a voxel too small for the map's extent
        return error_response(422, str(exc))
    return Response(
        buf.getvalue(),
        media_type=MEDIA_TYPES[format],
        headers={"Content-Disposition": f'attachment; filename="{DOWNLOAD_NAMES[format]}"'},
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
