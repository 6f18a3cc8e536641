"""AMAPT training data: rendered endoluminal frames with per-airway labels (paper section II-A).

Each frame is a virtual bronchoscopy of the plan's lumen mesh from a camera pose drawn inside
the lumen (:class:`PoseConfig`: along the centerline, or turning into a child near a
bifurcation), given a randomised appearance (:class:`AppearanceConfig`), and
labelled for every airway id ``0 .. A-1`` (``A = 300``; ids at or above the tree's branch count
are all zeros and ``branch_exists`` is False for them).

Label rules (:class:`LabelConfig` holds the numbers)
----------------------------------------------------
A centerline point ``p`` (``p_cam = cam_T_ct p``, mm) is *visible* when all of:

1. it is in front of the camera: ``z > 0.1 mm``;
2. it is within range: ``|p_cam| <= 40 mm`` (Euclidean, from the camera centre);
3. it is in the field of view: its pinhole pixel rounds to a pixel of the image, and, when the
   frame has lens distortion, its distorted pixel lies inside the image too;
4. it is not occluded: the rendered linear depth ``D`` at its pixel (the farthest in the 3 x 3
   window around it) satisfies ``D >= z - 0.3 r``, ``r`` the lumen radius at ``p``. The point
   lies inside the tube, so if nothing blocks the line of sight the ray to it goes on to a wall
   *beyond* it (``D > z``); a wall nearer than the point (a bend, a carina, a neighbouring
   tube) hides it.

Per airway ``i``:

- ``is_vis[i]``: some point of branch ``i`` is visible;
- the *reference point* is the distal-most visible point (largest index along the branch,
  proximal -> distal): ``position_mm[i]`` is it in ``cam`` (mm), ``direction[i]`` the unit
  distal tangent there in ``cam``, ``ref_px[i]`` its (column, row) in the delivered image
  (distortion included); zeros, zeros and NaN where not visible;
- ``sub_vis[i]``: branch ``i`` has children and its last point (the bifurcation) is visible by
  the same rule.

Folder layout (``FORMAT_VERSION`` 1)::

    manifest.json      format, version, plan path and tree hash, camera, max_airways, n_frames,
                       seed, generator parameters, branch_exists, shards [{file, first_frame,
                       n_frames, bytes, sha256}]; rewritten (atomically) after every shard
    shard_00000.npz    images uint8 (n, H, W, 3); is_vis, sub_vis uint8 (n, A); position_mm,
                       direction float32 (n, A, 3) in cam; ref_px float32 (n, A, 2);
                       ct_T_cam float64 (n, 4, 4) (OpenCV camera, LPS mm);
                       branch_id_at_center, pose_branch_id int16 (n,); frame_index int64 (n,)

Frame ``k`` of seed ``s`` is drawn from ``numpy.random.default_rng([s, k])`` alone, so a dataset
is reproducible, an interrupted run resumed (``resume=True``) equals an uninterrupted one, and
so does a run rendered by several worker processes (``workers``).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import math
import os
import re
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from app import __version__
from app.pipeline.airway_tree import AirwayTree
from app.pipeline.amapt._dataset_appearance import (
    AppearanceConfig,
    LensDistortion,
    draw_shading,
    randomise_image,
)
from app.pipeline.amapt._dataset_geometry import (
    MAX_AIRWAYS,
    DatasetError,
    FrameLabels,
    LabelConfig,
    LabelMaker,
    PoseConfig,
    SampledPose,
    branch_weights,
    camera_pose,
    sample_pose,
)
from app.pipeline.amapt._dataset_shape import (
    ShapeConfig,
    draw_reshape,
    offset_surface,
    reshape_tree,
)
from app.pipeline.amapt._dataset_tubes import TubeConfig, draw_tube_mesh, tree_cones
from app.pipeline.amapt.given_poses import GivenPoses, jitter_pose
from app.pipeline.atomic import remove_stale_temporaries, write_bytes_atomic, write_json_atomic
from app.pipeline.render import CameraModel, EndoscopeRenderer, label_faces_by_branch
from app.pipeline.surface import smooth_surface

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "MAX_AIRWAYS",
    "AmaptDataset",
    "AppearanceConfig",
    "DatasetConfig",
    "DatasetError",
    "DatasetFrame",
    "FrameGenerator",
    "FrameLabels",
    "LabelConfig",
    "LabelMaker",
    "LensDistortion",
    "LumenScene",
    "PoseConfig",
    "SampledPose",
    "ShapeConfig",
    "TubeConfig",
    "camera_pose",
    "generate_dataset",
    "mesh_signed_distance",
    "open_dataset",
    "reshaped_scene",
    "sample_pose",
    "scene_base",
    "tree_cones",
    "tree_sha256",
]

FORMAT = "spreg-amapt-dataset"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
_SHARD_RE = re.compile(r"^shard_\d{5}\.npz$")

Progress = Callable[[float, str], None]


@dataclass(frozen=True)
class DatasetConfig:
    """Everything that defines the frames besides the scene and the seed."""

    camera: CameraModel = field(default_factory=lambda: CameraModel(224, 224, math.radians(60)))
    max_airways: int = MAX_AIRWAYS
    frames_per_shard: int = 256
    poses: PoseConfig = field(default_factory=PoseConfig)
    labels: LabelConfig = field(default_factory=LabelConfig)
    appearance: AppearanceConfig = field(default_factory=AppearanceConfig)
    #: Phong shading (interpolated vertex normals): a network then does not learn the facets of
    #: the planned mesh, which the camera's view of the real (or simulated) airway does not have
    smooth_shading: bool = True
    #: frames are drawn from smoothly reshaped copies of the plan (mesh and tree together; a
    #: share of them start from a tube model of the tree instead of the mesh), so a network
    #: learns the airways' layout rather than one segmentation's exact shape and surface
    shape: ShapeConfig = field(default_factory=ShapeConfig)
    #: a share of the frames from given camera poses (e.g. those an AMAPT-driven survey took,
    #: see :mod:`.given_poses`), rendered from the plan's own mesh (pushed out by the middle of
    #: ``shape.wall_offset_mm`` when reshaping is on); None: every pose sampled
    given_poses: GivenPoses | None = None

    def __post_init__(self) -> None:
        if not 1 <= self.max_airways <= 4096:
            raise ValueError(f"max_airways must be in 1..4096, got {self.max_airways}")
        if self.frames_per_shard < 1:
            raise ValueError(f"frames_per_shard must be >= 1, got {self.frames_per_shard}")

    def generator_params(self) -> dict:
        """The JSON form written to (and compared from) the manifest."""
        params = {"frames_per_shard": self.frames_per_shard,
                  "poses": asdict(self.poses), "labels": asdict(self.labels),
                  "appearance": asdict(self.appearance),
                  "smooth_shading": self.smooth_shading, "shape": asdict(self.shape)}
        if self.given_poses is not None:  # absent otherwise: older manifests stay resumable
            params["given_poses"] = self.given_poses.params()
        return json.loads(json.dumps(params))


def tree_sha256(tree: AirwayTree) -> str:
    """SHA-256 of the tree's canonical JSON (ids, topology and geometry): ties labels to a plan."""
    text = json.dumps(tree.to_dict(), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def mesh_signed_distance(vertices_ct: NDArray, faces: NDArray
                         ) -> Callable[[NDArray], NDArray[np.float64]]:
    """A function (N, 3) LPS points -> signed distance to the closed mesh (mm, negative inside)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices_ct, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)))

    def signed_distance(points_ct: NDArray) -> NDArray[np.float64]:
        q = o3d.core.Tensor(np.ascontiguousarray(points_ct, dtype=np.float32).reshape(-1, 3))
        return scene.compute_signed_distance(q, nsamples=3).numpy().astype(np.float64)

    return signed_distance


@dataclass(frozen=True, eq=False)
class LumenScene:
    """What frames are made of: the centerline tree and the lumen mesh (LPS mm).

    ``absent`` names the tree's branches the mesh leaves out (a pruned tube model's): they are
    never labelled visible and get no camera poses."""

    tree: AirwayTree
    vertices_ct: NDArray
    faces: NDArray
    source: str = ""
    absent: frozenset[int] = frozenset()

    @classmethod
    def from_plan(cls, plan_dir: str | os.PathLike) -> LumenScene:
        """The plan's tree and render mesh (``lumen.ply``)."""
        from app.pipeline.plan import load_plan

        plan = load_plan(plan_dir)
        mesh = plan.lumen_mesh
        return cls(plan.tree, np.asarray(mesh.vertices), np.asarray(mesh.faces), str(plan_dir))


@dataclass(frozen=True, eq=False)
class DatasetFrame:
    """One generated frame: the image, its labels and how it was made."""

    image: NDArray[np.uint8]  # (H, W, 3)
    labels: FrameLabels
    pose: SampledPose
    branch_id_at_center: int  # branch id of the wall hit by the central ray (-1: none)
    lens_k1: float


class _SceneTools:
    """The renderer, signed distance, labeller and pose weights of one scene.

    ``face_branch_ids`` the faces' airway ids when known (a reshaped scene keeps the plan's:
    same faces, same airways); else each face gets its nearest centerline's."""

    def __init__(self, scene: LumenScene, cfg: DatasetConfig,
                 face_branch_ids: NDArray[np.int32] | None = None) -> None:
        v, f = np.asarray(scene.vertices_ct), np.asarray(scene.faces)
        self.scene = scene
        self.face_branch_ids = (label_faces_by_branch(v, f, scene.tree)
                                if face_branch_ids is None else face_branch_ids)
        self.renderer = EndoscopeRenderer(
            v, f, camera=cfg.camera, face_branch_ids=self.face_branch_ids,
            smooth=cfg.smooth_shading)
        self.base_shading = self.renderer.shading
        self.sdf = mesh_signed_distance(v, f)
        self.labels = LabelMaker(scene.tree, cfg.camera, cfg.labels, max_airways=cfg.max_airways,
                                 absent=scene.absent)
        self.weights = branch_weights(scene.tree, cfg.poses, cfg.max_airways, absent=scene.absent)


def scene_base(scene: LumenScene, config: ShapeConfig, seed: int, key: int) -> LumenScene:
    """What reshaped copy ``key`` of the dataset with ``seed`` starts from: a share
    ``config.tubes.fraction`` of the copies a tube model of ``scene``'s tree with the same tree
    (see :mod:`._dataset_tubes`), the others ``scene``'s own mesh pushed out along its normals
    by a draw from ``config.wall_offset_mm`` (same faces and tree; ``scene`` itself when the
    draw is 0 or reshaping is off)."""
    rng = np.random.default_rng([int(seed), int(key), 0x70BE])
    if not config.enabled:
        return scene
    if rng.random() < config.tubes.fraction:
        mesh, gone = draw_tube_mesh(rng, scene.tree, config.tubes)
        return LumenScene(scene.tree, np.asarray(mesh.vertices), np.asarray(mesh.faces),
                          scene.source, absent=gone)
    offset = float(np.random.default_rng([int(seed), int(key), 0x0FF5]).uniform(
        *config.wall_offset_mm))
    if offset == 0:
        return scene
    return LumenScene(scene.tree, offset_surface(scene.vertices_ct, scene.faces, scene.tree,
                                                 offset), scene.faces, scene.source)


def reshaped_scene(scene: LumenScene, config: ShapeConfig, seed: int, key: int) -> LumenScene:
    """Reshaped copy ``key`` of ``scene`` for the dataset with ``seed`` (the plan's own scene
    when reshaping is off): mesh vertices and tree through one smooth map, then the mesh
    smoothed by a random number of Taubin passes (same faces; none for a coarse mesh, see
    :class:`ShapeConfig`)."""
    if not config.enabled:
        return scene
    rng = np.random.default_rng([int(seed), int(key), 0x5A7E])
    axis = np.concatenate([b.points for b in scene.tree.branches])
    f = draw_reshape(rng, config, axis.mean(axis=0),
                     points=np.concatenate([axis, np.asarray(scene.vertices_ct)]))
    faces = np.asarray(scene.faces)
    passes = int(rng.integers(config.smoothing_iterations[0], config.smoothing_iterations[1] + 1))
    mesh = trimesh.Trimesh(f(scene.vertices_ct), faces, process=False)
    ends = mesh.vertices[mesh.edges]  # every face's three edges, (3F, 2, 3)
    if len(ends) and np.median(np.linalg.norm(ends[:, 1] - ends[:, 0], axis=1)) \
            > config.smoothing_max_edge_mm:
        passes = 0
    vertices = smooth_surface(mesh, passes).vertices
    return LumenScene(reshape_tree(scene.tree, f), np.asarray(vertices), faces, scene.source,
                      absent=scene.absent)


_GIVEN_CLEARANCE_MM = 0.3


class FrameGenerator:
    """Renders and labels frames of one scene (builds the ray-casting structures once per
    scene shape: the plan's own, and with reshaping on one per ``frames_per_shape`` frames)."""

    def __init__(self, scene: LumenScene, config: DatasetConfig | None = None) -> None:
        self.scene = scene
        self.config = cfg = config or DatasetConfig()
        self._plan_tools = _SceneTools(scene, cfg)
        self._shape_key: tuple[int, int] | None = None
        self._shape_tools = self._plan_tools
        rays = cfg.camera.ray_directions()
        self._rays_z1 = (rays / rays[..., 2:]).astype(np.float32)
        self._given = self._usable_given_poses()
        if self._given is not None:  # to describe a given pose by its nearest axis point
            points = [(b.id, k, p) for b in scene.tree.branches for k, p in enumerate(b.points)]
            self._axis_ids = np.array([(i, k) for i, k, _ in points])
            self._axis_kd = cKDTree(np.array([p for _, _, p in points]))
        self._given_tools = self._plan_tools
        if self._given is not None and cfg.shape.enabled and max(cfg.shape.wall_offset_mm) > 0:
            # rendered on the plan's mesh pushed out by the middle of the copies' range, so
            # that the given poses see the lumen width the drawn ones do
            wider = LumenScene(scene.tree, offset_surface(
                scene.vertices_ct, scene.faces, scene.tree,
                float(np.mean(cfg.shape.wall_offset_mm))), scene.faces, scene.source)
            self._given_tools = _SceneTools(wider, cfg, self._plan_tools.face_branch_ids)

    def _usable_given_poses(self) -> NDArray[np.float64] | None:
        """The given cameras inside the plan's lumen (at least ``_GIVEN_CLEARANCE_MM`` from its
        wall): a pose from a drive on another surface of the same airways can lie outside."""
        given = self.config.given_poses
        if given is None:
            return None
        ok = self._plan_tools.sdf(given.ct_T_cam[:, :3, 3]) <= -_GIVEN_CLEARANCE_MM
        if not ok.any():
            raise DatasetError(f"none of the {len(ok)} given camera poses lies inside the "
                               "plan's lumen (are they in this plan's CT frame?)")
        return given.ct_T_cam[ok]

    def _tools_for(self, seed: int, index: int) -> _SceneTools:
        shape = self.config.shape
        if not shape.enabled:
            return self._plan_tools
        key = (int(seed), int(index) // shape.frames_per_shape)
        if key != self._shape_key:
            base = scene_base(self.scene, shape, *key)
            # a copy of the plan's mesh keeps its faces, and with them their airway ids
            face_ids = self._plan_tools.face_branch_ids if base.faces is self.scene.faces \
                else None
            self._shape_tools = _SceneTools(reshaped_scene(base, shape, *key), self.config,
                                            face_ids)
            self._shape_key = key
        return self._shape_tools

    def frame(self, seed: int, index: int) -> DatasetFrame:
        """Frame ``index`` of the dataset with ``seed`` (depends on nothing else)."""
        cfg = self.config
        tools = self._tools_for(seed, index)
        rng = np.random.default_rng([int(seed), int(index)])
        if self._given is not None and rng.random() < cfg.given_poses.fraction:
            return self._render(self._given_tools, self._given_pose(rng), rng)
        pose = sample_pose(tools.scene.tree, rng, cfg.poses, signed_distance=tools.sdf,
                           weights=tools.weights)
        return self._render(tools, pose, rng)

    def _given_pose(self, rng: np.random.Generator) -> SampledPose:
        """A jittered copy of a random given pose, described against the nearest centerline
        point (its branch, index, distance and the tilt from its tangent)."""
        given, sdf = self.config.given_poses, self._plan_tools.sdf
        base = self._given[int(rng.integers(len(self._given)))]
        ct_T_cam = jitter_pose(base, rng, given,
                               lambda p: bool(sdf(p[None])[0] <= -_GIVEN_CLEARANCE_MM))
        dist, j = self._axis_kd.query(ct_T_cam[:3, 3])
        bid, k = (int(v) for v in self._axis_ids[j])
        tangent = self.scene.tree[bid].tangents[k]
        tilt = math.acos(float(np.clip(ct_T_cam[:3, 2] @ tangent, -1.0, 1.0)))
        return SampledPose(ct_T_cam, bid, k, float(dist), tilt, False, given=True)

    def render_at(self, pose: SampledPose, rng: np.random.Generator) -> DatasetFrame:
        """The frame of the plan's own scene at a given pose, its appearance drawn from ``rng``
        (``frame`` after the pose draw; benchmarks use it to show other poses the way training
        frames look)."""
        return self._render(self._plan_tools, pose, rng)

    def _render(self, tools: _SceneTools, pose: SampledPose,
                rng: np.random.Generator) -> DatasetFrame:
        cfg = self.config
        app = cfg.appearance
        k1 = float(rng.uniform(*app.lens_k1)) if app.enabled else 0.0
        lens = LensDistortion(cfg.camera, k1)
        renderer = tools.renderer
        renderer.shading = (draw_shading(rng, app, tools.base_shading) if app.enabled
                            else tools.base_shading)
        res = renderer.render(pose.ct_T_cam)
        labels = tools.labels(pose.ct_T_cam, res.depth_mm, lens)
        image = res.rgb
        if app.enabled:
            image = randomise_image(res.rgb, res.depth_mm, pose.ct_T_cam, rng, app,
                                    rays_z1=self._rays_z1, lens=lens)
        h, w = res.branch_id.shape
        return DatasetFrame(image, labels, pose, int(res.branch_id[h // 2, w // 2]), k1)


# --- writing -----------------------------------------------------------------------------------
def _shard_arrays(frames: list[DatasetFrame], first: int) -> dict[str, NDArray]:
    lab = [fr.labels for fr in frames]
    return {
        "images": np.stack([fr.image for fr in frames]),
        "is_vis": np.stack([lb.is_vis for lb in lab]).astype(np.uint8),
        "sub_vis": np.stack([lb.sub_vis for lb in lab]).astype(np.uint8),
        "position_mm": np.stack([lb.position_mm for lb in lab]).astype(np.float32),
        "direction": np.stack([lb.direction for lb in lab]).astype(np.float32),
        "ref_px": np.stack([lb.ref_px for lb in lab]).astype(np.float32),
        "ct_T_cam": np.stack([fr.pose.ct_T_cam for fr in frames]).astype(np.float64),
        "branch_id_at_center": np.array([fr.branch_id_at_center for fr in frames], np.int16),
        "pose_branch_id": np.array([fr.pose.branch_id for fr in frames], np.int16),
        "frame_index": np.arange(first, first + len(frames), dtype=np.int64),
    }


def _manifest(scene: LumenScene, cfg: DatasetConfig, seed: int, target: int) -> dict:
    tree = scene.tree
    n_addr = min(len(tree), cfg.max_airways)
    cam = cfg.camera
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "software_version": __version__,
        "plan": {"path": scene.source, "tree_sha256": tree_sha256(tree),
                 "n_branches": len(tree), "n_addressable": n_addr},
        "camera": {"width": cam.width, "height": cam.height,
                   "fov_deg": round(math.degrees(cam.fov_rad), 9), "convention": "OpenCV",
                   "intrinsics": cam.K.tolist()},
        "frame": "cam (OpenCV: +z view, +x right, +y down); ct_T_cam in LPS", "unit": "mm",
        "max_airways": cfg.max_airways,
        "n_frames": 0,
        "target_frames": int(target),
        "seed": int(seed),
        "generator": cfg.generator_params(),
        "branch_exists": [i < n_addr for i in range(cfg.max_airways)],
        "shards": [],
    }


def _compatible(old: dict, new: dict) -> list[str]:
    keys = ("format_version", "max_airways", "seed", "generator", "branch_exists")
    diff = [k for k in keys if old.get(k) != new[k]]
    if old.get("plan", {}).get("tree_sha256") != new["plan"]["tree_sha256"]:
        diff.append("plan.tree_sha256")
    if {k: old.get("camera", {}).get(k) for k in ("width", "height", "fov_deg")} != {
            k: new["camera"][k] for k in ("width", "height", "fov_deg")}:
        diff.append("camera")
    return diff


def _encode_shard(frames: list[DatasetFrame], first: int) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **_shard_arrays(frames, first))
    return buf.getvalue()


_worker_generator: FrameGenerator | None = None  # one per worker process


def _init_worker(scene: LumenScene, config: DatasetConfig) -> None:
    global _worker_generator
    _worker_generator = FrameGenerator(scene, config)


def _worker_shard(seed: int, first: int, count: int) -> bytes:
    gen = _worker_generator
    assert gen is not None, "the worker was not initialised"
    return _encode_shard([gen.frame(seed, k) for k in range(first, first + count)], first)


def _render_shards(scene: LumenScene, cfg: DatasetConfig, seed: int,
                   ranges: list[tuple[int, int]], workers: int, report: Progress,
                   n_frames: int) -> Iterator[tuple[int, int, bytes]]:
    """``(first, count, npz bytes)`` of each shard, in order; with ``workers`` > 1 the shards
    are rendered by that many processes (each with its own ray-casting scene), a few ahead."""
    if workers <= 1:
        gen = FrameGenerator(scene, cfg)
        for first, count in ranges:
            frames = []
            for k in range(first, first + count):
                frames.append(gen.frame(seed, k))
                report((k + 1) / n_frames, f"frame {k + 1} of {n_frames}")
            yield first, count, _encode_shard(frames, first)
        return
    import multiprocessing
    from collections import deque
    from concurrent.futures import ProcessPoolExecutor

    # spawn, not fork: the parent may hold open3d's and torch's threads
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_init_worker, initargs=(scene, cfg))
    try:
        todo, running = deque(ranges), deque()
        while todo or running:
            while todo and len(running) < 2 * workers:
                first, count = todo.popleft()
                running.append((first, count, pool.submit(_worker_shard, seed, first, count)))
            first, count, fut = running.popleft()
            data = fut.result()
            report((first + count) / n_frames, f"frame {first + count} of {n_frames}")
            yield first, count, data
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def generate_dataset(scene: LumenScene, out_dir: str | os.PathLike, n_frames: int, *,
                     seed: int = 0, config: DatasetConfig | None = None, resume: bool = False,
                     overwrite: bool = False, progress: Progress | None = None,
                     workers: int = 1) -> AmaptDataset:
    """Render, label and write ``n_frames`` frames of ``scene`` into ``out_dir``.

    Shards are written one at a time (each atomically, then the manifest), so an interruption
    leaves a valid smaller dataset. ``resume`` continues an existing folder made with the same
    scene, seed and configuration up to ``n_frames`` in total; ``overwrite`` deletes the
    folder's manifest and shards first (nothing else). ``progress(fraction, message)`` is
    called after every frame (after every shard with several workers); raising from it stops
    the run after the last complete shard. ``workers`` processes render shards in parallel;
    the files are the same whatever their number (frame ``k`` depends on the seed and ``k``).
    """
    cfg = config or DatasetConfig()
    if int(n_frames) < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if int(seed) < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    out = Path(out_dir)
    remove_stale_temporaries(out)  # a shard's, from a run killed while writing it
    report = progress or (lambda f, m: None)
    if resume and overwrite:
        raise ValueError("resume or overwrite, not both: resume continues the frames there, "
                         "overwrite deletes them")
    manifest = _manifest(scene, cfg, seed, n_frames)
    if (out / MANIFEST).exists() and overwrite:
        for p in out.iterdir():
            if p.name == MANIFEST or _SHARD_RE.match(p.name):
                p.unlink()
    if (out / MANIFEST).exists():
        if not resume:
            raise FileExistsError(f"{out} already holds a dataset (resume or overwrite it)")
        existing = open_dataset(out)
        existing.verify()  # a damaged shard is found before new frames are rendered after it
        old = existing.manifest
        diff = _compatible(old, manifest)
        if diff:
            raise DatasetError(f"{out / MANIFEST}: cannot resume, it differs in {', '.join(diff)}")
        manifest["shards"] = old["shards"]
        manifest["n_frames"] = old["n_frames"]
    elif out.exists() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"{out} exists and is not empty (choose a new folder or overwrite)")
    out.mkdir(parents=True, exist_ok=True)
    done = manifest["n_frames"]
    manifest["target_frames"] = max(int(n_frames), done)
    report(done / n_frames if n_frames else 1.0, f"{done} of {n_frames} frames")
    ranges = [(first, min(cfg.frames_per_shard, n_frames - first))
              for first in range(done, n_frames, cfg.frames_per_shard)]
    shards = _render_shards(scene, cfg, seed, ranges, int(workers), report, n_frames)
    with contextlib.closing(shards):  # stops the workers on an error or an interruption
        for first, count, data in shards:
            assert first == done
            name = f"shard_{len(manifest['shards']):05d}.npz"
            write_bytes_atomic(out / name, data)
            manifest["shards"].append({"file": name, "first_frame": done, "n_frames": count,
                                       "bytes": len(data),
                                       "sha256": hashlib.sha256(data).hexdigest()})
            done += count
            manifest["n_frames"] = done
            write_json_atomic(out / MANIFEST, manifest, indent=1)
    return open_dataset(out)


# --- reading -----------------------------------------------------------------------------------
_KEYS = {  # name: (dtype, per-frame shape with A = max_airways, H, W)
    "images": (np.uint8, ("H", "W", 3)), "is_vis": (np.uint8, ("A",)),
    "sub_vis": (np.uint8, ("A",)), "position_mm": (np.float32, ("A", 3)),
    "direction": (np.float32, ("A", 3)), "ref_px": (np.float32, ("A", 2)),
    "ct_T_cam": (np.float64, (4, 4)), "branch_id_at_center": (np.int16, ()),
    "pose_branch_id": (np.int16, ()), "frame_index": (np.int64, ()),
}


class AmaptDataset:
    """A dataset folder opened by :func:`open_dataset` (numpy only; load shards on demand).

    Attributes
    ----------
    path : Path
    manifest : dict
    camera : CameraModel
    max_airways : int
    branch_exists : (A,) bool
    """

    def __init__(self, path: Path, manifest: dict) -> None:
        self.path = path
        self.manifest = manifest
        cam = manifest["camera"]
        self.camera = CameraModel(int(cam["width"]), int(cam["height"]),
                                  math.radians(float(cam["fov_deg"])))
        self.max_airways = int(manifest["max_airways"])
        self.branch_exists = np.asarray(manifest["branch_exists"], dtype=bool)
        self._cache: tuple[int, dict[str, NDArray]] | None = None

    def __len__(self) -> int:
        return int(self.manifest["n_frames"])

    @property
    def shards(self) -> list[dict]:
        return list(self.manifest["shards"])

    @property
    def tree_sha256(self) -> str | None:
        """SHA-256 of the airway tree the frames were labelled from (:func:`tree_sha256`), or
        None for a manifest that does not record it."""
        sha = self.manifest.get("plan", {}).get("tree_sha256")
        return sha if isinstance(sha, str) else None

    def load_shard(self, i: int, *, verify: bool = True) -> dict[str, NDArray]:
        """Arrays of shard ``i`` (keys as in the module docstring); checks its SHA-256 first."""
        entry = self.manifest["shards"][i]
        path = self.path / entry["file"]
        try:
            data = path.read_bytes()
        except OSError as e:
            raise DatasetError(f"{path}: cannot read shard ({e})") from e
        if verify and hashlib.sha256(data).hexdigest() != entry["sha256"]:
            raise DatasetError(f"{path}: sha256 does not match the manifest (damaged or changed "
                               "after writing); regenerate the dataset")
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError) as e:
            raise DatasetError(f"{path}: not a readable shard ({e})") from e
        dims = {"A": self.max_airways, "H": self.camera.height, "W": self.camera.width}
        n = int(entry["n_frames"])
        for key, (dtype, shape) in _KEYS.items():
            want = (n, *(dims.get(s, s) for s in shape))
            a = arrays.get(key)
            if a is None or a.dtype != dtype or a.shape != want:
                got = "missing" if a is None else f"{a.dtype} {a.shape}"
                raise DatasetError(f"{path}: array {key!r} should be {np.dtype(dtype)} {want}, "
                                   f"found {got}")
        return arrays

    def iter_shards(self, *, verify: bool = True) -> Iterator[dict[str, NDArray]]:
        for i in range(len(self.manifest["shards"])):
            yield self.load_shard(i, verify=verify)

    def verify(self) -> None:
        """Check every shard's SHA-256 and arrays (raises :class:`DatasetError`)."""
        for _ in self.iter_shards():
            pass

    def frame(self, k: int) -> dict[str, NDArray]:
        """Frame ``k``'s arrays (the shard holding it stays cached until another is needed)."""
        if not 0 <= k < len(self):
            raise IndexError(f"frame {k} out of range 0..{len(self) - 1}")
        for i, e in enumerate(self.manifest["shards"]):
            if e["first_frame"] <= k < e["first_frame"] + e["n_frames"]:
                if self._cache is None or self._cache[0] != i:
                    self._cache = (i, self.load_shard(i))
                j = k - e["first_frame"]
                return {key: a[j] for key, a in self._cache[1].items()}
        raise DatasetError(f"{self.path / MANIFEST}: no shard holds frame {k}")

    def load(self, keys: tuple[str, ...] | None = None) -> dict[str, NDArray]:
        """All frames, concatenated (``keys`` to load only some arrays)."""
        parts: dict[str, list[NDArray]] = {}
        for arrays in self.iter_shards():
            for k, a in arrays.items():
                if keys is None or k in keys:
                    parts.setdefault(k, []).append(a)
        return {k: np.concatenate(v) for k, v in parts.items()}


def _require(cond: bool, where: Path, what: str) -> None:
    if not cond:
        raise DatasetError(f"{where}: {what}")


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def open_dataset(path: str | os.PathLike) -> AmaptDataset:
    """Open a dataset folder after validating its manifest and the presence of its shards.

    Raises :class:`DatasetError` naming the file and field at fault. Shard contents are checked
    (SHA-256, dtypes and shapes) when they are loaded, or all at once by
    :meth:`AmaptDataset.verify`.
    """
    d = Path(path)
    mpath = d / MANIFEST
    try:
        m = json.loads(mpath.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"{mpath}: not a readable dataset manifest ({e})") from e
    _require(isinstance(m, dict) and m.get("format") == FORMAT, mpath, f"not a {FORMAT} manifest")
    _require(m.get("format_version") == FORMAT_VERSION, mpath,
             f"format_version {m.get('format_version')!r} is not supported (this software reads "
             f"{FORMAT_VERSION})")
    for key in ("camera", "max_airways", "n_frames", "seed", "generator", "branch_exists",
                "shards", "plan"):
        _require(key in m, mpath, f"field {key!r} is missing")
    cam = m["camera"]
    _require(isinstance(cam, dict) and all(_is_int(cam.get(k)) and cam[k] >= 2
                                           for k in ("width", "height"))
             and _is_number(cam.get("fov_deg")) and 0 < cam["fov_deg"] < 180,
             mpath, "field 'camera' needs width and height (integers >= 2) and fov_deg "
             "(0-180 degrees)")
    a = m["max_airways"]
    _require(_is_int(a) and a >= 1, mpath, "field 'max_airways' must be a positive int")
    _require(_is_int(m["n_frames"]) and m["n_frames"] >= 0, mpath,
             "field 'n_frames' must be an int >= 0")
    _require(isinstance(m["branch_exists"], list) and len(m["branch_exists"]) == a
             and all(isinstance(b, bool) for b in m["branch_exists"]), mpath,
             f"field 'branch_exists' must list {a} booleans")
    plan = m["plan"]
    _require(isinstance(plan, dict) and isinstance(plan.get("tree_sha256", ""), str)
             and isinstance(plan.get("path", ""), str), mpath,
             "field 'plan' must be an object (path, tree_sha256)")
    _require(isinstance(m["shards"], list), mpath, "field 'shards' must be a list")
    total = 0
    for i, e in enumerate(m["shards"]):
        ok = (isinstance(e, dict) and isinstance(e.get("file"), str)
              and _SHARD_RE.match(e["file"]) is not None and _is_int(e.get("n_frames"))
              and e["n_frames"] >= 1 and e.get("first_frame") == total
              and isinstance(e.get("sha256"), str) and len(e["sha256"]) == 64)
        _require(ok, mpath, f"shards[{i}] is malformed (file, first_frame, n_frames, sha256)")
        f = d / e["file"]
        _require(f.is_file(), f, "shard listed in the manifest is missing")
        if "bytes" in e:
            _require(f.stat().st_size == e["bytes"], f,
                     f"size {f.stat().st_size} differs from the manifest's {e['bytes']} bytes")
        total += e["n_frames"]
    _require(total == m["n_frames"], mpath,
             f"n_frames {m['n_frames']} differs from the shards' total {total}")
    return AmaptDataset(d, m)
