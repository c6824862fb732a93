"""A floor plan for CAD: the detected walls and corners (and the trajectory) as SVG or DXF.

Both drawings use the map's world frame in metres (x forward of the start pose, y left).

SVG: ``PX_PER_M`` pixels per metre, y flipped (SVG's y grows downwards): a world point
(x, y) is drawn at ``u = (x - x0) * PX_PER_M``, ``v = (y1 - y) * PX_PER_M`` where (x0, y1)
is the drawing's top-left corner in the world (the extent of the walls, corners and
trajectory plus a margin, on whole metres); the root element says so in ``data-x0-m``,
``data-y1-m`` and ``data-px-per-m``. Groups: ``grid`` (a line on every whole metre),
``trajectory`` (a polyline), ``walls`` (one line each), ``corners`` (a circle and a label
``C<i>`` each), ``scale-bar`` (a bar of ``scale_m`` metres with its length written).

DXF (ezdxf, R2010, ``$INSUNITS`` = 6, metres): layer WALLS (a LINE per wall), CORNERS (a
POINT, a CIRCLE of ``CORNER_RADIUS_M`` and a TEXT label per corner), TRAJECTORY (one
LWPOLYLINE).
"""

from __future__ import annotations

import io
import math
from typing import TYPE_CHECKING, BinaryIO
from xml.etree import ElementTree as ET

import numpy as np

from server.core.landmarks.detection import Landmarks

if TYPE_CHECKING:
    from ezdxf.document import Drawing

PX_PER_M = 50.0
MARGIN_M = 1.0
CORNER_RADIUS_M = 0.05
#: The trajectory is drawn with at most this many vertices (evenly sub-sampled).
MAX_TRAJECTORY_VERTICES = 5000
LAYERS = {"WALLS": 7, "CORNERS": 1, "TRAJECTORY": 5}  # ACI colours: white/black, red, blue


def _trajectory_xy(trajectory: np.ndarray) -> np.ndarray:
    xy = np.asarray(trajectory, dtype=float).reshape(-1, 4)[:, 1:3]
    if len(xy) > MAX_TRAJECTORY_VERTICES:
        idx = np.linspace(0, len(xy) - 1, MAX_TRAJECTORY_VERTICES).round().astype(int)
        xy = xy[idx]
    return xy


def _extent(landmarks: Landmarks, xy: np.ndarray) -> tuple[float, float, float, float]:
    pts = [xy] + [np.vstack([w.line.start, w.line.end]) for w in landmarks.walls]
    pts += [c.xy[None, :] for c in landmarks.corners]
    allp = np.vstack([p for p in pts if len(p)] or [np.zeros((1, 2))])
    x0, y0 = np.floor(allp.min(axis=0) - MARGIN_M)
    x1, y1 = np.ceil(allp.max(axis=0) + MARGIN_M)
    return float(x0), float(y0), float(x1), float(y1)


def _scale_length(width_m: float) -> float:
    """A round scale-bar length: the largest of 1, 2, 5 x 10^k m within a fifth of the width."""
    target = max(width_m / 5.0, 1e-3)
    k = math.floor(math.log10(target))
    return max(m * 10.0**k for m in (1, 2, 5) if m * 10.0**k <= target)


def svg_text(landmarks: Landmarks, trajectory: np.ndarray) -> str:
    """The floor plan as an SVG document (see the module docstring)."""
    xy = _trajectory_xy(trajectory)
    x0, y0, x1, y1 = _extent(landmarks, xy)
    s = PX_PER_M

    def uv(x: float, y: float) -> tuple[str, str]:
        return f"{(x - x0) * s:.2f}", f"{(y1 - y) * s:.2f}"

    w, h = (x1 - x0) * s, (y1 - y0) * s
    root = ET.Element(
        "svg",
        {
            "xmlns": "http://www.w3.org/2000/svg",
            "width": f"{w:.0f}",
            "height": f"{h:.0f}",
            "viewBox": f"0 0 {w:.2f} {h:.2f}",
            "data-x0-m": repr(x0),
            "data-y1-m": repr(y1),
            "data-px-per-m": repr(s),
        },
    )
    ET.SubElement(root, "title").text = "robotino-slam floor plan (world frame, metres)"
    ET.SubElement(root, "rect", {"width": "100%", "height": "100%", "fill": "white"})
    grid = ET.SubElement(root, "g", {"id": "grid", "stroke": "#dddddd", "stroke-width": "1"})
    for x in range(int(x0), int(x1) + 1):
        u, _ = uv(x, 0)
        ET.SubElement(grid, "line", {"x1": u, "y1": "0", "x2": u, "y2": f"{h:.2f}"})
    for y in range(int(y0), int(y1) + 1):
        _, v = uv(0, y)
        ET.SubElement(grid, "line", {"x1": "0", "y1": v, "x2": f"{w:.2f}", "y2": v})
    if len(xy) >= 2:
        traj = ET.SubElement(
            root,
            "g",
            {"id": "trajectory", "stroke": "#3366cc", "fill": "none", "stroke-width": "1"},
        )
        ET.SubElement(traj, "polyline", {"points": " ".join(",".join(uv(*p)) for p in xy)})
    walls = ET.SubElement(root, "g", {"id": "walls", "stroke": "black", "stroke-width": "3"})
    for i, wall in enumerate(landmarks.walls):
        (ux1, vy1), (ux2, vy2) = uv(*wall.line.start), uv(*wall.line.end)
        attrs = {"id": f"wall-{i}", "x1": ux1, "y1": vy1, "x2": ux2, "y2": vy2}
        ET.SubElement(walls, "line", attrs)
    corners = ET.SubElement(root, "g", {"id": "corners", "fill": "#cc2222"})
    for i, c in enumerate(landmarks.corners):
        u, v = uv(*c.xy)
        ET.SubElement(corners, "circle", {"id": f"corner-{i}", "cx": u, "cy": v, "r": "4"})
        label = ET.SubElement(
            corners, "text", {"x": f"{float(u) + 6:.2f}", "y": f"{float(v) - 6:.2f}"}
        )
        label.set("font-size", "12")
        label.set("font-family", "sans-serif")
        label.text = f"C{i}"
    length = _scale_length(x1 - x0)
    bar = ET.SubElement(root, "g", {"id": "scale-bar", "data-length-m": repr(length)})
    bx, by = 0.5 * s, h - 0.4 * s
    ET.SubElement(
        bar,
        "line",
        {
            "x1": f"{bx:.2f}",
            "y1": f"{by:.2f}",
            "x2": f"{bx + length * s:.2f}",
            "y2": f"{by:.2f}",
            "stroke": "black",
            "stroke-width": "4",
        },
    )
    text = ET.SubElement(bar, "text", {"x": f"{bx:.2f}", "y": f"{by - 8:.2f}"})
    text.set("font-size", "12")
    text.set("font-family", "sans-serif")
    text.text = f"{length:g} m"
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode")


def dxf_document(landmarks: Landmarks, trajectory: np.ndarray) -> Drawing:
    """The floor plan as an ezdxf drawing (see the module docstring)."""
    import ezdxf  # imported here: it takes a second, which every command would pay

    doc = ezdxf.new("R2010", setup=True)
    doc.units = ezdxf.units.M
    doc.header["$MEASUREMENT"] = 1  # metric
    for name, colour in LAYERS.items():
        doc.layers.add(name, color=colour)
    msp = doc.modelspace()
    for wall in landmarks.walls:
        start, end = (tuple(float(v) for v in p) for p in (wall.line.start, wall.line.end))
        msp.add_line(start, end, dxfattribs={"layer": "WALLS"})
    for i, c in enumerate(landmarks.corners):
        x, y = (float(v) for v in c.xy)
        msp.add_point((x, y), dxfattribs={"layer": "CORNERS"})
        msp.add_circle((x, y), CORNER_RADIUS_M, dxfattribs={"layer": "CORNERS"})
        msp.add_text(
            f"C{i}", height=0.15, dxfattribs={"layer": "CORNERS", "insert": (x + 0.08, y + 0.08)}
        )
    xy = _trajectory_xy(trajectory)
    if len(xy) >= 2:
        msp.add_lwpolyline([tuple(p) for p in xy.tolist()], dxfattribs={"layer": "TRAJECTORY"})
    return doc


def write_svg(landmarks: Landmarks, trajectory: np.ndarray, out: BinaryIO) -> None:
    """Write the SVG floor plan to ``out`` (UTF-8)."""
    out.write(svg_text(landmarks, trajectory).encode("utf-8"))


def write_dxf(landmarks: Landmarks, trajectory: np.ndarray, out: BinaryIO) -> None:
    """Write the DXF floor plan to ``out`` (ASCII DXF in the drawing's encoding)."""
    doc = dxf_document(landmarks, trajectory)
    text = io.StringIO()
    doc.write(text)
    out.write(text.getvalue().encode(doc.output_encoding))
