"""Benchmark: virtual-bronchoscopy frames per second at 256 x 256 along the default phantom.

``python bench/render.py`` renders 200 poses along the trachea and main bronchi of the default
phantom's lumen mesh (0.7 mm marching cubes) and prints the median frame time of the full render
(rays, cast, shading, depth, branch ids) beside the baseline in the same run: open3d's own
``cast_rays`` alone on the same rays, the floor any renderer on this library pays. It does so
for smooth (Phong-interpolated) shading and for the default flat shading (the faces' normals).
Writes ``bench/out/render.json``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import open3d as o3d

from app.pipeline.phantom import PhantomConfig, build_phantom
from app.pipeline.render import CameraModel, EndoscopeRenderer, label_faces_by_branch


def _poses(tree) -> list[np.ndarray]:
    out = []
    for name in ("Trachea", "RMB", "LMB"):
        b = tree.by_name(name)
        for i in np.linspace(0, len(b.points) - 1, 67).astype(int):
            z = b.tangents[i]
            x = np.cross(z, [1.0, 0.0, 0.0])
            x /= np.linalg.norm(x)
            t = np.eye(4)
            t[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
            t[:3, 3] = b.points[i]
            out.append(t)
    return out


def main() -> None:
    truth = build_phantom(PhantomConfig(spacing_mm=(3.0, 3.0, 3.0))).truth
    mesh = truth.lumen_mesh(step_mm=0.7)
    ids = label_faces_by_branch(mesh.vertices, mesh.faces, truth.tree)
    cam = CameraModel(256, 256)
    poses = _poses(truth.tree)
    rows = []
    print(f"{'shading':>8} {'faces':>8} {'frames':>6} {'render_ms':>9} {'fps':>6} "
          f"{'cast_only_ms':>12} {'render/cast':>11}")
    for smooth in (True, False):
        r = EndoscopeRenderer(mesh.vertices, mesh.faces, face_branch_ids=ids, camera=cam,
                              smooth=smooth)
        r.render(poses[0])  # warm-up
        full, cast_only = [], []
        for t in poses:
            t0 = time.perf_counter()
            r.render(t)
            full.append(time.perf_counter() - t0)
            dirs = r._dirs_cam @ t[:3, :3].T.astype(np.float32)
            rays = o3d.core.Tensor(np.ascontiguousarray(np.concatenate(
                [np.broadcast_to(t[:3, 3].astype(np.float32), dirs.shape), dirs], 1)))
            t0 = time.perf_counter()
            r._scene.cast_rays(rays)
            cast_only.append(time.perf_counter() - t0)
        row = {"shading": "smooth" if smooth else "flat", "faces": len(mesh.faces),
               "size": [cam.width, cam.height], "frames": len(poses),
               "render_ms_median": 1e3 * float(np.median(full)),
               "render_fps_median": 1.0 / float(np.median(full)),
               "cast_only_ms_median": 1e3 * float(np.median(cast_only)),
               "render_over_cast": float(np.median(full) / np.median(cast_only))}
        rows.append(row)
        print(f"{row['shading']:>8} {row['faces']:>8} {row['frames']:>6} "
              f"{row['render_ms_median']:>9.1f} {row['render_fps_median']:>6.0f} "
              f"{row['cast_only_ms_median']:>12.1f} {row['render_over_cast']:>11.2f}")
    out = Path(__file__).resolve().parent / "out"
    out.mkdir(exist_ok=True)
    (out / "render.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
