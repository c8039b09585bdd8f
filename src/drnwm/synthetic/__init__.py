"""Synthetic 3-D world with exact geometry: scene, renderer, trajectories, dataset writer.

    from drnwm.synthetic import World, default_camera, project, generate_dataset
    world = World.from_seed(0)
    cam = default_camera(224)
    rgb, depth = world.render(pose, cam)            # uint8 (H, W, 3), float32 (H, W) camera z
    poses = world.sample_trajectory(80, rng)        # float64 (T, 3) at 4 Hz
    uv, z = project(points_world, pose, cam)        # = drnwm.geometry.camera.project_points
"""

from drnwm.geometry.camera import project_points as project
from drnwm.synthetic.dataset import METRIC_WAYPOINT_SPACING, generate_dataset
from drnwm.synthetic.scene import BOX, CYLINDER, GROUND, SKY, WALL, Hits, World, WorldParams, default_camera
from drnwm.synthetic.trajectory import sample_trajectory

__all__ = ["World", "WorldParams", "Hits", "default_camera", "project", "generate_dataset", "sample_trajectory",
           "METRIC_WAYPOINT_SPACING", "SKY", "GROUND", "WALL", "BOX", "CYLINDER"]
