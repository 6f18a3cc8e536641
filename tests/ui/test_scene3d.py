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


def test_a_replay_drawn_in_a_clients_scene_stays_out_of_the_shared_one():
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        view = SceneView(server)

        class _OwnScene:  # what a client's scene is asked to do
            def __init__(self) -> None:
                self.added: list[str] = []

            def add_point_cloud(self, name, *args, **kwargs) -> None:
                self.added.append(name)

            def remove_by_name(self, name) -> None:
                self.added.remove(name)

        own = _OwnScene()
        view.show_review(np.random.default_rng(1).random((40, 3)) * 50, 40, own)
        assert own.added == ["/review"]
        assert "/review" not in server.scene._handle_from_node_name
        view.show_review(None, 0, own)
        assert own.added == []
    finally:
        server.stop()
