"""The oracle perceiver: perfect AMAPT labels from the simulator's true camera pose.

For the upper-bound benchmark of the traversal (``bench/traversal.py --driver oracle``) and
for runs without trained weights. It reads the hidden truth (:meth:`SimWorld.true_ct_T_cam`), so
it belongs to the simulator, never to the traversal: the controller sees only the
:class:`~app.pipeline.perception.AirwayPrediction` it returns, as from the network.

The labels follow the training rule (:class:`~app.pipeline.amapt.dataset.LabelMaker`) for the
plan's airway ids, with occlusion tested against the depth of the *true* anatomy at the true
pose (what the camera really sees; the plan's surface can differ from it, e.g. at a narrow
ostium), so "oracle" means "a network that makes no mistake", with probabilities 0 or 1.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from app.devices.sim.world import SimWorld
from app.pipeline.airway_tree import AirwayTree
from app.pipeline.amapt._dataset_geometry import MAX_AIRWAYS, LabelMaker
from app.pipeline.perception import AirwayPrediction
from app.pipeline.render import CameraModel, EndoscopeRenderer

__all__ = ["OraclePerceiver"]


class OraclePerceiver:
    """A :class:`~app.pipeline.perception.Perceiver` that knows the true camera pose.

    Parameters
    ----------
    world
        The simulation whose camera pose is read at each call (the frame is ignored: the pose
        is the one at the time of the call, which in stepped runs is the frame's).
    tree
        The plan's airway tree (its ids are the ones the route uses).
    label_size_px
        Resolution of the depth image used for the occlusion test (the field of view is the
        simulated camera's).
    """

    def __init__(self, world: SimWorld, tree: AirwayTree, *, label_size_px: int = 96,
                 max_airways: int = MAX_AIRWAYS) -> None:
        sim_cam = world.config.camera
        self._world = world
        self.camera = CameraModel(label_size_px, label_size_px, sim_cam.fov_rad)
        mesh = world._anatomy.mesh
        self._renderer = EndoscopeRenderer(np.asarray(mesh.vertices), np.asarray(mesh.faces),
                                           camera=self.camera)
        self._labels = LabelMaker(tree, self.camera, max_airways=max_airways)

    def describe(self) -> dict:
        """For a session's metadata: perfect labels from the simulator's true pose."""
        return {"kind": "oracle", "label_size_px": self.camera.width}

    def predict(self, image: NDArray[np.uint8], t_s: float, frame_index: int
                ) -> AirwayPrediction:
        ct_T_cam = self._world.true_ct_T_cam()
        depth = self._renderer.render(ct_T_cam).depth_mm
        lab = self._labels(ct_T_cam, depth)
        return AirwayPrediction(t_s, frame_index, lab.is_vis.astype(np.float64),
                                lab.sub_vis.astype(np.float64), lab.position_mm, lab.direction)
