"""Synthetic datasets in the real on-disk layouts, with exactly known geometry, for tests and demos.

Four modules, one job each (every name below is importable from here, as before the split):

- :mod:`~sand_jax.data.synthetic.render`: textured plane scenes (the corridor, the streets
  along a route) and their nearest-hit ray casting, camera views and simulated lidar;
- :mod:`~sand_jax.data.synthetic.routes`: route geometry (segments, length, poses along it);
- :mod:`~sand_jax.data.synthetic.writers`: the writers of small datasets in the KITTI odometry
  and depth + pose layouts (:func:`write_synthetic_kitti`, :func:`write_synthetic_kitti_route`,
  :func:`write_synthetic_depth_pose`), which the tests and users call;
- :mod:`~sand_jax.data.synthetic.cli`: the command line of the long drive::

    python -m sand_jax.data.synthetic --out DIR [--frames 300] [--speed 1.0] [--size 128x416]
        [--seed 0] [--sequence 00] [--cameras 0,1,2,3] [--no-lidar] [--no-occluders]

Underscore names are shared between these modules only.
"""

# Everything importable from the single module this package replaced stays importable here: the
# names of __all__, and the constants, CLI and helpers that callers and tests import by name.
from sand_jax.data.synthetic.cli import build_parser, main
from sand_jax.data.synthetic.render import (
    CAMERA_HEIGHT,
    ROUTE_DRAW_RANGE,
    SKY,
    Plane,
    SyntheticScene,
    _near,  # noqa: F401  the tests check the draw-range culling against full casts
    _PlaneBatch,  # noqa: F401
)
from sand_jax.data.synthetic.routes import RouteSegment, check_route, plan_route, route_length, route_poses
from sand_jax.data.synthetic.writers import (
    CAMERA_T,
    MAX_IMAGE_SIDE,
    MAX_SUPERSAMPLE,
    SyntheticDepthPose,
    SyntheticKitti,
    check_destination,
    write_synthetic_depth_pose,
    write_synthetic_kitti,
    write_synthetic_kitti_route,
)

__all__ = [
    "Plane",
    "SyntheticDepthPose",
    "SyntheticKitti",
    "SyntheticScene",
    "ROUTE_DRAW_RANGE",
    "check_destination",
    "check_route",
    "plan_route",
    "route_length",
    "route_poses",
    "write_synthetic_depth_pose",
    "write_synthetic_kitti",
    "write_synthetic_kitti_route",
]
