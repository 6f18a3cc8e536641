"""The 3D view: airway display mesh with branch labels, route, landmarks (the targets of the
target error), CT slice planes at the tip, EM trajectory, tip.

Drawn in metres (viser's scale) with the carina at the origin; the patient frame underneath is
LPS with +z superior. Before registration the EM trajectory is drawn as recorded, in the
tracker frame (it is not in the CT yet: the page says so); after, it is mapped into the CT by
``ct_T_em`` and the DA-ICP points are coloured by their residual.
"""

from __future__ import annotations

import threading

import numpy as np
import viser
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from app.pipeline.preview import GENERATION_COLOURS
from app.pipeline.transforms import transform_points
from app.ui._frames import residual_colours

__all__ = ["M_PER_MM", "SceneView"]

M_PER_MM = 1e-3


class SceneView:
    """Owns the shared 3D scene of one server (every client sees the same)."""

    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        self._origin_ct = np.zeros(3)
        self._plan: object = None  # the plan drawn (held, so that its identity stays unique)
        self._lock = threading.Lock()
        self._n_traj = -1
        self._reg_key: object = None
        self._tip = None
        self._slices = None
        server.scene.set_up_direction("+z")
        cam = server.initial_camera
        cam.position = (0.0, -0.32, 0.04)  # in front of the patient (anterior is -y)
        cam.look_at = (0.0, 0.0, -0.02)
        cam.up = (0.0, 0.0, 1.0)

    def _to_scene(self, points_ct: NDArray) -> NDArray[np.float32]:
        p = (np.asarray(points_ct, dtype=np.float64).reshape(-1, 3) - self._origin_ct)
        return (p * M_PER_MM).astype(np.float32)

    # ------------------------------------------------------------------ the plan
    def show_plan(self, plan, route) -> None:
        """Mesh (opaque, decimated), centerline by generation, names, route, landmarks; None
        removes them (a new CT loaded, a plan redone or failed), and the trajectories too."""
        with self._lock:
            if self._plan is plan:
                return
            self._plan = plan
            scene = self.server.scene
            for name in ("/airway", "/route", "/landmarks", "/em", "/icp"):
                scene.remove_by_name(name)  # the previous patient's, or the previous plan's
            self._n_traj, self._reg_key = -1, None
            if plan is None:
                return
            tree = plan.tree
            self._origin_ct = tree[0].points[-1].copy()  # the carina
            mesh = plan.display_mesh
            scene.add_mesh_simple("/airway/surface", self._to_scene(mesh.vertices),
                                  np.asarray(mesh.faces, dtype=np.uint32), color=(235, 170, 160),
                                  opacity=None, side="double")
            segs, colours = [], []
            for br in tree.branches:
                p = self._to_scene(br.points)
                segs.append(np.stack([p[:-1], p[1:]], axis=1))
                c = GENERATION_COLOURS[br.generation % len(GENERATION_COLOURS)]
                colours.append(np.broadcast_to(np.array(c, np.uint8), (len(p) - 1, 2, 3)))
            scene.add_line_segments("/airway/centerline", np.concatenate(segs),
                                    np.concatenate(colours), thickness=2.0,
                                    thickness_units="screen")
            for br in tree.branches:
                if br.name and br.generation <= 3:
                    mid = self._to_scene(br.points[len(br.points) // 2])[0]
                    scene.add_label(f"/airway/labels/{br.id}", br.name, position=tuple(mid),
                                    font_screen_scale=0.8)
            pts = np.concatenate([tree[i].points[::4] for i in route.ids])
            scene.add_spline_catmull_rom("/route", self._to_scene(pts), color=(40, 160, 40),
                                         thickness=3.0, thickness_units="screen")
            for lm in plan.landmarks:
                at = tuple(self._to_scene(lm.point_ct)[0])
                scene.add_icosphere(f"/landmarks/{lm.key}", radius=2.5 * M_PER_MM,
                                    color=(40, 90, 230), position=at)
                scene.add_label(f"/landmarks/{lm.key}/label", f"target {lm.key}",
                                position=(0.0, 0.0, 4 * M_PER_MM), font_screen_scale=0.7)
            self._n_traj, self._reg_key = -1, None

    def show_slices(self, planes) -> None:
        """CT planes (``SlicePlane``s) in place in the 3D view; None removes them."""
        if planes is self._slices:
            return
        self._slices = planes
        if not planes:
            self.server.scene.remove_by_name("/slices")
            return
        for p in planes:
            y = -p.row_dir  # viser's image plane: +x to the right, +y up the image
            rot = np.stack([p.col_dir, y, np.cross(p.col_dir, y)], axis=1)
            x, yq, z, w = Rotation.from_matrix(rot).as_quat()
            self.server.scene.add_image(
                f"/slices/{p.name}", p.image, p.width_mm * M_PER_MM, p.height_mm * M_PER_MM,
                format="jpeg", jpeg_quality=80, wxyz=(w, x, yq, z),
                position=tuple(float(v) for v in self._to_scene(p.centre_ct)[0]),
                cast_shadow=False, receive_shadow=False)

    # ------------------------------------------------------------------ live
    def show_trajectory(self, points_em: NDArray, ct_T_em: NDArray | None) -> None:
        """The EM trajectory: raw (orange, tracker frame) or registered into the CT (green)."""
        n = len(points_em)
        key = (n, None if ct_T_em is None else float(np.asarray(ct_T_em).sum()))
        if key == (self._n_traj, self._reg_key):
            return
        self._n_traj, self._reg_key = key
        scene = self.server.scene
        if n == 0:  # a new drive, or none yet: no old trajectory stays on screen
            scene.remove_by_name("/em")
            return
        if ct_T_em is None:
            pts, colour, name, other = points_em, (255, 140, 0), "/em/raw", "/em/registered"
        else:
            pts, colour = transform_points(ct_T_em, points_em), (20, 200, 60)
            name, other = "/em/registered", "/em/raw"
        scene.remove_by_name(other)
        scene.add_point_cloud(name, self._to_scene(pts[:: max(1, n // 4000)]), colors=colour,
                              point_size=1.2 * M_PER_MM, point_shape="circle")

    def show_residuals(self, points_em: NDArray | None, residuals_mm: NDArray | None,
                       ct_T_em: NDArray | None) -> None:
        """DA-ICP's points in the CT coloured by residual (green 0 mm .. red >= 5 mm)."""
        if points_em is None or ct_T_em is None:
            self.server.scene.remove_by_name("/icp")
            return
        pts = self._to_scene(transform_points(ct_T_em, points_em))
        self.server.scene.add_point_cloud("/icp", pts, colors=residual_colours(residuals_mm),
                                          point_size=2.0 * M_PER_MM, point_shape="circle")

    def show_tip(self, em_T_tip: NDArray | None, ct_T_em: NDArray | None) -> None:
        """The scope tip (a small camera frustum) in the CT; only once registered (before,
        where the tip lies in the CT is not known)."""
        if em_T_tip is None or ct_T_em is None:
            if self._tip is not None:
                self._tip.visible = False
            return
        pose = ct_T_em @ em_T_tip
        x, y, z, w = Rotation.from_matrix(pose[:3, :3]).as_quat()
        position = tuple(float(v) for v in self._to_scene(pose[:3, 3])[0])
        if self._tip is None:
            self._tip = self.server.scene.add_camera_frustum(
                "/tip", fov=np.radians(60.0), aspect=1.0, scale=2 * M_PER_MM,
                color=(250, 220, 0))
        with self.server.atomic():
            self._tip.wxyz, self._tip.position, self._tip.visible = (w, x, y, z), position, True

    def show_review(self, points_em: NDArray | None, upto: int, scene=None) -> None:
        """A replayed session's trajectory up to sample ``upto`` (purple; in the CT or the
        tracker frame as the Review panel chose), in ``scene``: the replaying browser's own
        (``client.scene``), else the shared one."""
        scene = scene if scene is not None else self.server.scene
        if points_em is None or upto <= 0:
            scene.remove_by_name("/review")
            return
        pts = points_em[:upto]
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if len(pts):
            scene.add_point_cloud("/review", self._to_scene(pts[::4]), colors=(160, 60, 220),
                                  point_size=1.2 * M_PER_MM, point_shape="circle")
