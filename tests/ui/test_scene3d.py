"""The shared 3D scene (a viser server, no browser): what a reset leaves on screen."""

from __future__ import annotations

import numpy as np
import viser

from app.ui.scene3d import SceneView


def test_an_emptied_trajectory_is_removed_from_the_scene():
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        view = SceneView(server)

        def em_nodes() -> list[str]:  # viser keeps its scene nodes by name
            return sorted(n for n in server.scene._handle_from_node_name if n.startswith("/em"))

        view.show_trajectory(np.random.default_rng(0).random((50, 3)) * 100, None)
        assert "/em/raw" in em_nodes()
        view.show_trajectory(np.zeros((0, 3)), None)  # a new CT loaded, a new drive begun
        assert em_nodes() == []
    finally:
        server.stop()
