"""Rendered Kalibr AprilGrids with their exact corners: test images for the detection engines.

A Kalibr AprilGrid (``target_type: aprilgrid``) is ``rows`` x ``cols`` tag36h11 tags with a
2-bit black border, ``size`` the black square's edge (Kalibr's ``tagSize``), a gap of
``spacing * size`` between neighbours (``tagSpacing``), ids row by row from 0, laid out as a real
grid is (:func:`tagslam.core.boards.aprilgrid_layout`).
The renderer is :class:`tagslam.sim.render.MarkerRenderer` with ``border_bits=2``; Kalibr's
small black squares between the tags are not drawn.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tagslam.core.boards import aprilgrid_layout
from tagslam.core.camera import CameraModel
from tagslam.core.geometry import make_T, rot_x, rot_y, rot_z
from tagslam.sim.render import MarkerRenderer, RenderOptions

# the tag-frame corners in tagslam's (OpenCV's) order, in units of the black square's edge
_CORNERS = np.array([[-0.5, 0.5], [0.5, 0.5], [0.5, -0.5], [-0.5, -0.5]])


@dataclass(frozen=True)
class AprilGrid:
    """A Kalibr AprilGrid's layout (m)."""

    rows: int = 6
    cols: int = 6
    size: float = 0.088
    spacing: float = 0.3

    @property
    def ids(self) -> np.ndarray:
        return np.arange(self.rows * self.cols)

    def T_board_tags(self) -> np.ndarray:
        """(N,4,4) tag poses in the board frame (origin at tag 0's centre), in id order: a real
        grid's layout (:func:`tagslam.core.boards.aprilgrid_layout`)."""
        layout = aprilgrid_layout(0, self.rows, self.cols, self.size, self.spacing)
        return np.stack([T for _, T in layout])

    @property
    def centre(self) -> np.ndarray:
        return self.T_board_tags()[:, :3, 3].mean(axis=0)


def T_cam_board_view(
    grid: AprilGrid,
    distance_m: float,
    yaw_deg: float = 0.0,
    pitch_deg: float = 0.0,
    roll_deg: float = 0.0,
) -> np.ndarray:
    """The board's pose for a camera looking at its centre from ``distance_m``, the board turned
    by ``yaw`` (about the camera's y), ``pitch`` (x) and ``roll`` (in its plane)."""
    R = (
        rot_y(np.radians(yaw_deg))
        @ rot_x(np.radians(pitch_deg))
        @ rot_x(np.pi)  # board z towards the camera, board y up in the image
        @ rot_z(np.radians(roll_deg))
    )
    return make_T(R, np.array([0.0, 0.0, distance_m]) - R @ grid.centre)


def true_corners(
    camera: CameraModel, grid: AprilGrid, T_cam_board: np.ndarray
) -> dict[int, np.ndarray]:
    """The exact distorted-pixel corners (4x2, tagslam's order) of every tag fully in view."""
    out: dict[int, np.ndarray] = {}
    for tag_id, T_board_tag in zip(grid.ids, grid.T_board_tags()):
        T = T_cam_board @ T_board_tag
        pts = np.c_[_CORNERS * grid.size, np.zeros(4)]
        uv, in_front = camera.project(pts @ T[:3, :3].T + T[:3, 3])
        if in_front.all() and camera.in_image(uv, margin_px=2.0).all():
            out[int(tag_id)] = uv
    return out


def render_aprilgrid(
    camera: CameraModel,
    grid: AprilGrid,
    T_cam_board: np.ndarray,
    options: RenderOptions | None = None,
    seed: int = 0,
) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """(8-bit greyscale image, exact corners of the tags fully in view) of one view."""
    opts = options or RenderOptions(wall=0.8, wall_texture=0.02)
    renderer = MarkerRenderer(camera, "tag36h11", opts, seed=seed, border_bits=2)
    T_cam_tags = T_cam_board[None] @ grid.T_board_tags()
    sizes = np.full(len(grid.ids), grid.size)
    image = renderer.render(grid.ids, sizes, T_cam_tags, rng=np.random.default_rng(seed))
    return image, true_corners(camera, grid, T_cam_board)
