"""Pictures of a reconstruction, rendered offscreen: the shaded mesh, the mesh coloured by its distance to
the ground truth (colour bar in cm), and the surfel render beside the input frame, composed into one PNG.

    image = mesh_image(vertices, faces)                                   # HxWx3 uint8
    image = mesh_image(vertices, faces, errors_cm=vertex_errors_cm(vertices, gt_vertices, gt_faces))
    write_summary_png("summary.png", vertices, faces, ground_truth=(gt_vertices, gt_faces),
                      views=[("input frame 89", rgb), ("surfel render", rendered)])

Meshes are drawn with back faces culled, as the reconstruction's faces point towards the cameras that saw
them: the ceiling and the near walls of a room seen from outside and above vanish and the inside shows.
pyvista (VTK) and matplotlib are imported inside the functions that use them; pyvista is told to render
offscreen (PYVISTA_OFF_SCREEN) so no display is needed.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["mesh_image", "vertex_errors_cm", "write_summary_png", "MAX_ERROR_CM"]

MAX_ERROR_CM = 5.0  # top of the error colour scale: the accuracy threshold of the metrics
# Direction from the mesh centre to the camera (before the up axis turns it): above and to one side.
_VIEW_DIRECTION = np.array([0.45, -0.75, 1.25])
_BACKGROUND = "white"
# The error colour bar: upright along the right edge, whole centimetres from 0 to MAX_ERROR_CM.
_ERROR_BAR = {"title": "cm", "vertical": True, "position_x": 0.87, "position_y": 0.15, "width": 0.07,
              "height": 0.7, "title_font_size": 14, "label_font_size": 12, "n_labels": 6, "fmt": "%.0f",
              "color": "black"}


def vertex_errors_cm(vertices: np.ndarray, gt_vertices: np.ndarray, gt_faces: np.ndarray, *, device=None) -> np.ndarray:
    """Distance (cm) from every vertex to the ground-truth mesh (metres in, exact point-to-triangle)."""
    from ..eval.evaluate import distance_to_mesh

    return distance_to_mesh(vertices, gt_vertices, gt_faces, device=device) * 100.0


def _pyvista():
    os.environ.setdefault("PYVISTA_OFF_SCREEN", "true")
    import pyvista as pv

    pv.OFF_SCREEN = True
    # offscreen rendering without an X server warns that it has none: not something to show the user
    import vtkmodules.vtkCommonCore as vtk_core

    vtk_core.vtkObject.GlobalWarningDisplayOff()
    return pv


def _camera(vertices: np.ndarray, up) -> list:
    """pyvista camera position (eye, focal point, view up) framing the mesh from above and aside."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    centre, size = 0.5 * (lo + hi), max(float(np.linalg.norm(hi - lo)), 1e-3)
    # Turn the Z-up view direction so that its vertical part lies along `up`.
    z = np.array([0.0, 0.0, 1.0])
    axis, cos = np.cross(z, up), float(z @ up)
    if np.linalg.norm(axis) < 1e-9:
        direction = _VIEW_DIRECTION * (1.0 if cos > 0 else -1.0)
    else:
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        direction = (np.eye(3) + k + k @ k / (1.0 + cos)) @ _VIEW_DIRECTION
    eye = centre + direction / np.linalg.norm(direction) * 1.4 * size
    return [tuple(eye), tuple(centre), tuple(up)]


def mesh_image(vertices: np.ndarray, faces: np.ndarray, *, errors_cm: np.ndarray | None = None,
               max_error_cm: float = MAX_ERROR_CM, size: tuple[int, int] = (480, 360), up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """An offscreen render of a triangle mesh (vertices Vx3 metres, faces Fx3) as an HxWx3 uint8 image of
    `size` (width, height): grey and shaded, or with `errors_cm` (V) coloured by error from 0 to
    `max_error_cm` (larger errors in the top colour) with a colour bar in cm. `up`: the world's up axis.
    The camera looks at the middle of the mesh's bounding box from above and aside."""
    pv = _pyvista()
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    plotter = pv.Plotter(off_screen=True, window_size=tuple(int(s) for s in size))
    try:
        plotter.set_background(_BACKGROUND)
        if len(faces):
            cells = np.concatenate([np.full((len(faces), 1), 3), faces], axis=1).ravel()
            surface = pv.PolyData(vertices, cells)
            if errors_cm is None:
                plotter.add_mesh(surface, color="lightgrey", smooth_shading=True, culling="back")
            else:
                surface.point_data["error [cm]"] = np.asarray(errors_cm, np.float64)
                plotter.add_mesh(surface, scalars="error [cm]", cmap="viridis", clim=(0.0, max_error_cm),
                                 culling="back", scalar_bar_args=_ERROR_BAR)
            plotter.camera_position = _camera(vertices, up)
        else:
            plotter.add_text("no mesh", position="upper_edge", color="black")
        return np.asarray(plotter.screenshot(return_img=True))[..., :3].copy()
    finally:
        plotter.close()


def _as_uint8(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)


def write_summary_png(path, vertices: np.ndarray, faces: np.ndarray, *, ground_truth=None, views=(),
                      size: tuple[int, int] = (480, 360), up=(0.0, 0.0, 1.0), device=None, title: str = "") -> Path:
    """One PNG: the shaded mesh, the error against `ground_truth` ((vertices, faces), metres) where given,
    and the `views` ((title, HxWx3 image: float in [0, 1] or uint8) pairs, e.g. the input frame and the
    surfel render of its pose). `size`: the (width, height) of each mesh render. Written under a temporary
    name and renamed. Returns the path."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    panels = [("mesh", mesh_image(vertices, faces, size=size, up=up))]
    if ground_truth is not None and len(faces):
        errors = vertex_errors_cm(vertices, *ground_truth, device=device)
        panels.append((f"distance to ground truth (median {np.median(errors):.2f} cm)",
                       mesh_image(vertices, faces, errors_cm=errors, size=size, up=up)))
    panels += [(name, _as_uint8(image)) for name, image in views]
    columns = 2 if len(panels) > 1 else 1
    rows = (len(panels) + columns - 1) // columns
    panel_inches = (size[0] / 100.0, size[1] / 100.0 + 0.4)
    figure = Figure(figsize=(columns * panel_inches[0], rows * panel_inches[1]), dpi=100)
    for i, (name, image) in enumerate(panels):
        axes = figure.add_subplot(rows, columns, i + 1)
        axes.imshow(image, interpolation="nearest" if image.shape[1] < size[0] // 2 else "antialiased")
        axes.set_title(name, fontsize=9)
        axes.set_axis_off()
    if title:
        figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        figure.savefig(tmp, format="png")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
