"""Seeded synthetic chest CT with an exactly known airway tree (the embedded default patient).

``build_phantom(PhantomConfig(seed=...))`` is deterministic: the same configuration gives the
same HU array, tree and lumen surface on every machine. The anatomy (see
:mod:`app.pipeline._phantom_body` and :mod:`app.pipeline._phantom_airways`):

- trachea 100-120 mm long and 15-18 mm wide, main carina, right main bronchus shorter and
  steeper than the left, lobar (RUL, BronInt, RML, RLL, LUL, Lingula, LLL) and segmental
  bronchi (RB1-RB10, LB1+2-LB10), then Kitaoka-style branching to generation 6 or more,
  confined to the lungs;
- airway wall of soft tissue 12 % of the diameter thick, lung parenchyma about -850 HU with
  texture, pulmonary arteries beside the bronchi, mediastinum and heart, chest wall with
  subcutaneous fat, ribs and spine, air outside, partial volume at every boundary and
  Gaussian noise (about 20 HU; about 60 HU for ``low_dose``).

On disk (:func:`write_phantom`)::

    DIR/dicom/CT00001.dcm ...      the CT series (CT Image Storage, LPS, RescaleIntercept -1024)
    DIR/truth/tree.json            ground-truth AirwayTree (LPS mm)
    DIR/truth/phantom.json         configuration and the exact lumen (one round cone per branch)
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from numpy.typing import ArrayLike, NDArray

from app.pipeline._phantom_airways import WALL_FRACTION, AirwayModel, grow_airways
from app.pipeline._phantom_body import BodyModel, sample_body
from app.pipeline._phantom_image import VoxelGrid, paint_cones, paint_ct
from app.pipeline.airway_tree import AirwayTree
from app.pipeline.atomic import atomic_dir, write_json_atomic
from app.pipeline.dicom_write import SeriesHeader, write_ct_series
from app.pipeline.sdf import RoundCone, union_sdf
from app.pipeline.surface import decimate, mesh_from_levelset
from app.pipeline.volume import CTVolume, SeriesInfo

__all__ = [
    "PHANTOM_VERSION",
    "SIZES",
    "Phantom",
    "PhantomConfig",
    "PhantomTruth",
    "build_phantom",
    "cached_phantom",
    "cones_mesh",
    "load_phantom_truth",
    "phantom_airway_tree",
    "write_phantom",
]

#: The anatomy generator's version: part of the random seed, so a new version is a new patient.
PHANTOM_VERSION = 2
#: Bump when the written files may change without a new anatomy (e.g. rounding), so caches are
#: rebuilt.
_CACHE_REVISION = 2

#: Named voxel sizes (mm, in-plane x, in-plane y, slice).
SIZES: dict[str, tuple[float, float, float]] = {
    "full": (0.8, 0.8, 1.0),
    "small": (1.6, 1.6, 2.0),
}


@dataclass(frozen=True)
class PhantomConfig:
    """What defines a phantom. Everything not listed is drawn from ``seed``.

    Attributes
    ----------
    seed : int
    spacing_mm : (3,) tuple of float
        Voxel size (column, row, slice) in mm.
    max_generation : int
        Grow every path at least to this generation where the lungs leave room (trachea = 0).
    noise_hu : float or None
        Standard deviation of the image noise; None draws 16-24 HU from the seed.
    low_dose : bool
        Triple the noise (a low-dose scan).
    extra_branch_probability : float
        Chance that a path grows one generation more (seed-controlled variety).
    patient_position : {"HFS", "FFS"}
        Head-first or feet-first supine: changes the slice order and in-plane axes written.
    matrix : (3,) tuple of int or None
        Fixed number of voxels (columns, rows, slices) centred on the anatomy, e.g.
        (512, 512, 400) for a clinical-size benchmark; None fits the field of view to the body.
    """

    seed: int = 0
    spacing_mm: tuple[float, float, float] = SIZES["full"]
    max_generation: int = 6
    noise_hu: float | None = None
    low_dose: bool = False
    extra_branch_probability: float = 0.15
    patient_position: str = "HFS"
    matrix: tuple[int, int, int] | None = None

    def __post_init__(self) -> None:
        if len(self.spacing_mm) != 3 or min(self.spacing_mm) <= 0 or max(self.spacing_mm) > 5:
            raise ValueError(f"spacing_mm must be three sizes in (0, 5] mm, got {self.spacing_mm}")
        object.__setattr__(self, "spacing_mm", tuple(float(s) for s in self.spacing_mm))
        if not 4 <= self.max_generation <= 9:
            raise ValueError(f"max_generation must be 4..9, got {self.max_generation}")
        if self.patient_position not in ("HFS", "FFS"):
            raise ValueError(f"patient_position must be HFS or FFS, got {self.patient_position!r}")
        if self.matrix is not None:
            if len(self.matrix) != 3 or min(self.matrix) < 8 or max(self.matrix) > 2048:
                raise ValueError(f"matrix must be three sizes in 8..2048, got {self.matrix}")
            object.__setattr__(self, "matrix", tuple(int(n) for n in self.matrix))

    def key(self) -> str:
        """A short hash of the configuration and the generator version (cache key)."""
        text = json.dumps({"v": PHANTOM_VERSION, "rev": _CACHE_REVISION, **asdict(self)},
                          sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True, eq=False)
class PhantomTruth:
    """The hidden truth of a phantom: the airway tree and its exact lumen surface."""

    config: PhantomConfig
    tree: AirwayTree
    lumen: tuple[RoundCone, ...] = field(repr=False)
    wall_fraction: float = WALL_FRACTION

    def lumen_sdf(self, points_ct: ArrayLike) -> NDArray[np.float64]:
        """Exact signed distance (mm, negative inside the lumen) at (N, 3) LPS points."""
        return union_sdf(points_ct, list(self.lumen))

    def lumen_mask(self, ct: CTVolume) -> NDArray[np.bool_]:
        """True where a voxel centre of ``ct`` lies inside the lumen (for evaluation)."""
        grid, flip = _axis_aligned_grid(ct)
        sdf = np.full(grid.shape, np.float32(1e3), dtype=np.float32)
        paint_cones(sdf, grid, self.lumen, margin_mm=1.0)
        mask = sdf < 0
        return mask[::-1, :, ::-1] if flip else mask

    def lumen_mesh(self, step_mm: float = 1.0, max_faces: int | None = None) -> trimesh.Trimesh:
        """The lumen surface (:func:`cones_mesh` of the exact lumen on a ``step_mm`` grid).

        With ``max_faces`` the mesh is decimated (e.g. 50 000 for the browser).
        """
        return cones_mesh(self.lumen, step_mm, max_faces)


def cones_mesh(cones: tuple[RoundCone, ...], step_mm: float = 1.0,
               max_faces: int | None = None) -> trimesh.Trimesh:
    """The surface of a union of round cones: marching cubes of its exact distance, sampled on
    an axis-aligned ``step_mm`` grid around them (decimated to ``max_faces`` when given)."""
    if not cones:
        raise ValueError("no cones to mesh")
    lo = np.min([c.bounds(2 * step_mm)[0] for c in cones], axis=0)
    hi = np.max([c.bounds(2 * step_mm)[1] for c in cones], axis=0)
    spacing = np.full(3, float(step_mm))
    shape = tuple(int(n) for n in np.ceil((hi - lo) / spacing).astype(int) + 1)
    grid = VoxelGrid(lo, spacing, shape)  # type: ignore[arg-type]
    sdf = np.full(shape, np.float32(4 * step_mm), dtype=np.float32)
    paint_cones(sdf, grid, cones, margin_mm=2 * step_mm)
    # a sample on (or a hair from) the level puts several of marching cubes' vertices on one
    # grid point, and the merged mesh has degenerate, non-manifold faces there (a radius a
    # whole number of steps from a grid-aligned axis does it): move such samples a micrometre out
    sdf[np.abs(sdf) < 1e-3] = np.float32(1e-3)
    mesh = mesh_from_levelset(sdf, grid.ct_T_ijk, 0.0)
    return decimate(mesh, max_faces) if max_faces else mesh


@dataclass(frozen=True, eq=False)
class Phantom:
    """A built phantom: its CT and its truth."""

    ct: CTVolume
    truth: PhantomTruth

    @property
    def tree(self) -> AirwayTree:
        return self.truth.tree


def _anatomy(config: PhantomConfig) -> tuple[np.random.Generator, BodyModel, AirwayModel]:
    """The phantom's body and airways, and the random stream the CT goes on drawing from."""
    rng = np.random.default_rng([config.seed, PHANTOM_VERSION])
    carina = np.array([rng.uniform(-8, 8), rng.uniform(-12, 4), rng.uniform(-230, -150)])
    trachea_length = rng.uniform(100.0, 120.0)
    trachea_radius = rng.uniform(7.5, 9.0)
    scale = rng.uniform(0.95, 1.06)
    up_z = carina[2] + trachea_length
    body = sample_body(rng, carina, up_z, scale)
    airways = grow_airways(
        rng, body, trachea_length_mm=trachea_length, trachea_radius_mm=trachea_radius,
        max_generation=config.max_generation,
        extra_branch_probability=config.extra_branch_probability,
    )
    return rng, body, airways


def phantom_airway_tree(config: PhantomConfig | None = None) -> AirwayTree:
    """The true airway tree of the phantom of ``config``, without building its CT (seconds
    less; the same tree as :func:`build_phantom`'s truth)."""
    return _anatomy(config or PhantomConfig())[2].tree


def build_phantom(config: PhantomConfig | None = None) -> Phantom:
    """Build the phantom CT and its ground truth (deterministic in ``config``)."""
    config = config or PhantomConfig()
    rng, body, airways = _anatomy(config)
    spacing = np.asarray(config.spacing_mm)
    if config.matrix is None:
        shape = tuple(int(n) for n in np.ceil((body.fov_max - body.fov_min) / spacing) + 1)
        origin = body.fov_min
    else:
        shape = config.matrix
        origin = (body.fov_min + body.fov_max) / 2 - (np.array(shape) - 1) / 2 * spacing
    grid = VoxelGrid(np.round(origin, 3), spacing, shape)  # type: ignore[arg-type]
    drawn_noise = 20.0 * rng.uniform(0.8, 1.2)  # always drawn: keeps later draws seed-stable
    noise = config.noise_hu if config.noise_hu is not None else drawn_noise
    if config.low_dose:
        noise *= 3.0
    hu = paint_ct(grid, body, airways, rng, noise_hu=noise)
    ct_T_ijk = grid.ct_T_ijk
    if config.patient_position == "FFS":
        # feet first: image columns run to patient right, slices from head to feet
        hu = np.ascontiguousarray(hu[::-1, :, ::-1])
        flip = np.diag([-1.0, 1.0, -1.0, 1.0])
        flip[0, 3], flip[2, 3] = shape[0] - 1, shape[2] - 1
        ct_T_ijk = ct_T_ijk @ flip
    info = SeriesInfo(
        source_path="", source_format="phantom", series_description="SpReg synthetic chest phantom",
        patient_name="SpReg^Phantom", patient_id=f"PHANTOM-{config.seed}",
        manufacturer="SpReg phantom", slice_thickness_mm=float(spacing[2]),
        notes=(f"phantom seed {config.seed}, noise {noise:.1f} HU",),
    )
    truth = PhantomTruth(config, airways.tree, airways.lumen)
    return Phantom(CTVolume(hu, ct_T_ijk, info), truth)


def _axis_aligned_grid(ct: CTVolume) -> tuple[VoxelGrid, bool]:
    m = ct.ct_T_ijk
    d = np.round(ct.direction, 6)
    if np.allclose(d, np.eye(3)):
        return VoxelGrid(m[:3, 3], ct.spacing_mm, ct.shape), False
    if np.allclose(d, np.diag([-1.0, 1.0, -1.0])):
        corner = ct.ijk_to_ct([[ct.shape[0] - 1, 0, ct.shape[2] - 1]])[0]
        return VoxelGrid(corner, ct.spacing_mm, ct.shape), True
    raise ValueError("lumen_mask supports the phantom's HFS/FFS axis-aligned grids only")


def write_phantom(phantom: Phantom, out_dir: str | os.PathLike, *,
                  overwrite: bool = False) -> Path:
    """Write ``DIR/dicom/`` and ``DIR/truth/`` atomically (see the module docstring)."""
    cfg = phantom.truth.config
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        header = SeriesHeader(patient_id=f"PHANTOM-{cfg.seed}",
                              series_description=f"SpReg phantom seed {cfg.seed}")
        write_ct_series(phantom.ct.hu, phantom.ct.ct_T_ijk, tmp / "dicom", header=header,
                        uid_entropy=["spreg-phantom", cfg.key()])
        phantom.tree.save(tmp / "truth" / "tree.json")
        write_json_atomic(tmp / "truth" / "phantom.json", {
            "format": "spreg-phantom-truth",
            "version": PHANTOM_VERSION,
            "frame": "LPS",
            "unit": "mm",
            "config": asdict(cfg),
            "wall_fraction": phantom.truth.wall_fraction,
            "lumen_round_cones": [c.to_list() for c in phantom.truth.lumen],
            "lumen_round_cones_layout": "ax, ay, az, bx, by, bz, r_a, r_b per branch id",
        }, indent=1)
    return Path(out_dir)


def load_phantom_truth(phantom_dir: str | os.PathLike) -> PhantomTruth:
    """Read ``DIR/truth/`` written by :func:`write_phantom`."""
    truth_dir = Path(phantom_dir) / "truth"
    try:
        doc = json.loads((truth_dir / "phantom.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{truth_dir / 'phantom.json'}: cannot read phantom truth: {e}") from e
    if doc.get("format") != "spreg-phantom-truth":
        raise ValueError(f"{truth_dir / 'phantom.json'}: not a phantom truth file")
    cfg = doc["config"]
    cfg["spacing_mm"] = tuple(cfg["spacing_mm"])
    return PhantomTruth(
        PhantomConfig(**cfg),
        AirwayTree.load(truth_dir / "tree.json"),
        tuple(RoundCone.from_list(v) for v in doc["lumen_round_cones"]),
        float(doc["wall_fraction"]),
    )


def cache_root() -> Path:
    """Where generated data is cached: ``$SPREG_CACHE`` or ``~/.cache/spreg``."""
    return Path(os.environ.get("SPREG_CACHE", Path.home() / ".cache" / "spreg"))


def cached_phantom(config: PhantomConfig | None = None) -> Path:
    """The folder of ``config``'s phantom in the cache, building it on first use."""
    config = config or PhantomConfig()
    path = cache_root() / "phantoms" / config.key()
    if not (path / "truth" / "phantom.json").is_file():
        write_phantom(build_phantom(config), path, overwrite=True)
    return path
