"""Map and trajectory downloads.

Each takes a snapshot under the session's lock (the map's finished chunks shared and its
open chunk copied, :meth:`MapStore.snapshot`; a trajectory's array copied) and serializes
and sends it outside the lock, so that no download, however large or slow its reader,
delays the session thread. Downloads are limited per client (:mod:`server.app.api.limits`).
"""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import PlainTextResponse, Response, StreamingResponse
from starlette.background import BackgroundTask

from server.app.api.deps import get_session
from server.app.api.limits import download_slot
from server.app.api.models import error_response
from server.app.session import Session
from server.io.export import (
    DOWNLOAD_NAMES,
    GRID_FORMAT,
    MEDIA_TYPES,
    MapSnapshot,
    iter_map,
    trajectory_text,
)
from server.io.occupancy_grid import RESOLUTION_M, Z_MAX_M, Z_MIN_M, grid_zip

router = APIRouter(prefix="/api", tags=["export"])


@router.get(
    "/map",
    response_class=Response,
    responses={429: {"description": "too many downloads from this client (Retry-After)"}},
)
def get_map(
    request: Request,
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
    slot = download_slot(request)
    if isinstance(slot, Response):
        return slot
    try:
        with session.reading() as p:
            grid = MapSnapshot.of(p, with_landmarks=False) if format == GRID_FORMAT else None
            store = p.map.snapshot() if grid is None else None
        if grid is not None:
            pieces = iter([grid_zip(grid.grid(z_min, z_max, resolution))])
        else:
            _, pieces = iter_map(store, format, voxel_m=voxel)
    except ValueError as exc:  # e.g. a voxel too small for the map's extent
        slot.release()
        return error_response(422, str(exc), [{"field": "voxel", "message": str(exc)}])
    except BaseException:
        slot.release()
        raise
    return StreamingResponse(
        slot.stream(pieces),
        media_type=MEDIA_TYPES[format],
        headers={"Content-Disposition": f'attachment; filename="{DOWNLOAD_NAMES[format]}"'},
        background=BackgroundTask(slot.release),
    )


@router.get(
    "/trajectory",
    response_class=PlainTextResponse,
    responses={
        409: {"description": "source=smoothed while the smoother is off (smoother.enabled)"},
        429: {"description": "too many downloads from this client (Retry-After)"},
    },
)
def get_trajectory(
    request: Request,
    format: Literal["csv", "tum"] = Query("csv"),
    source: Literal["ekf", "odometry", "northstar", "smoothed"] = Query("ekf"),
    session: Session = Depends(get_session),
) -> Response:
    """A trajectory as CSV (t,x,y,theta) or TUM (t x y z qx qy qz qw). ``smoothed``: the
    smoother's pose at every odometry reading (the trajectory the map follows); 409 when
    the smoother is off."""
    slot = download_slot(request)
    if isinstance(slot, Response):
        return slot
    try:
        with session.reading() as p:
            if source == "smoothed":
                if p.smoother is None:
                    return error_response(
                        409,
                        "the smoother is off: there is no smoothed trajectory "
                        "(start a session with smoother.enabled = true)",
                        [{"field": "source", "message": "the smoother is off"}],
                    )
                rows = p.smoother.trajectory()
            else:
                log = {
                    "ekf": p.trajectory,
                    "odometry": p.odometry_trajectory,
                    "northstar": p.northstar_trajectory,
                }[source]
                rows = log.array.copy()
        text = trajectory_text(rows, format)
    finally:
        slot.release()
    return PlainTextResponse(text, media_type="text/csv" if format == "csv" else "text/plain")
