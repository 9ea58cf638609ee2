"""Grasping soft tissue: connect constraints retargeted to the vertices under the jaws."""

from __future__ import annotations

import mujoco
import numpy as np

from robots.scene_builder import SceneModel


class GraspController:
    """Attaches the nearest tissue vertices to the instrument when the jaws close on them.

    Args:
        scene: The compiled scene (grasp slots, tissue vertex bodies).
        reach_m: Largest distance from the jaw centre to a vertex that gets grasped [m].
    """

    def __init__(self, scene: SceneModel, reach_m: float = 0.012) -> None:
        self.scene = scene
        self.reach_m = reach_m
        self.grasped_bodies: list[int] = []

    @property
    def holding(self) -> bool:
        return bool(self.grasped_bodies)

    def grasp(self, data: mujoco.MjData, jaw_centre_m: np.ndarray) -> int:
        """Attach up to GRASP_SLOTS vertices within reach; returns how many were grasped."""
        m = self.scene.model
        self.release(data)
        verts = self.scene.tissue_vertex_body_ids
        pos = data.xpos[verts]
        dist = np.linalg.norm(pos - jaw_centre_m, axis=1)
        order = np.argsort(dist)
        chosen = [
            int(verts[i]) for i in order[: len(self.scene.grasp_eq_ids)] if dist[i] <= self.reach_m
        ]
        b1 = m.body("instrument").id
        r1 = data.xmat[b1].reshape(3, 3)
        for eq, body in zip(self.scene.grasp_eq_ids, chosen, strict=False):
            m.eq_obj2id[eq] = body
            # Anchor on the instrument where the vertex is now, so grasping adds no jump.
            m.eq_data[eq, 0:3] = r1.T @ (data.xpos[body] - data.xpos[b1])
            m.eq_data[eq, 3:6] = 0.0
            data.eq_active[eq] = 1
        self.grasped_bodies = chosen
        return len(chosen)

    def release(self, data: mujoco.MjData) -> None:
        """Let go of everything."""
        for eq in self.scene.grasp_eq_ids:
            data.eq_active[eq] = 0
        self.grasped_bodies = []
