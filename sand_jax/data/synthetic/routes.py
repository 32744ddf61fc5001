"""Route geometry of the synthetic street drive: segments, their arc length, and cam0 poses along them.

A route is a sequence of segments from the origin with heading +z (cam0 of frame 0: x right,
y down, z forward): ``("straight", length_m)`` or ``("turn", angle_deg, radius_m)``, angle > 0
turning right (towards +x from the heading), < 0 left. :func:`plan_route` draws one of any
length from a seed; :func:`route_poses` drives it at a constant speed on the road's centre line.
No rendering here: :mod:`sand_jax.data.synthetic.render` builds the streets along a route.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["RouteSegment", "check_route", "plan_route", "route_length", "route_poses"]

# A route segment: ("straight", length_m) or ("turn", angle_deg, radius_m), angle > 0 turning
# right (towards +x from the heading), < 0 left.
RouteSegment = tuple


def check_route(route: list[RouteSegment] | tuple[RouteSegment, ...]) -> tuple[RouteSegment, ...]:
    """Validates a route: a non-empty sequence of ``("straight", length_m)`` and
    ``("turn", angle_deg, radius_m)`` (``0 < |angle| <= 180``, ``radius >= 10`` m so that the
    inner facades stay off the road). Returns it as a tuple of tuples of floats."""
    out = []
    if not isinstance(route, (list, tuple)) or not route:
        raise ValueError(f"route must be a non-empty list of segments; got {route!r}")
    for k, seg in enumerate(route):
        if not isinstance(seg, (list, tuple)) or not seg or seg[0] not in ("straight", "turn"):
            raise ValueError(f"route segment {k} must be ('straight', m) or ('turn', deg, radius_m); got {seg!r}")
        try:
            values = tuple(float(v) for v in seg[1:])
        except (TypeError, ValueError):
            raise ValueError(f"route segment {k} has non-numeric values: {seg!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"route segment {k} has non-finite values: {seg!r}")
        if seg[0] == "straight":
            if len(values) != 1 or values[0] <= 0:
                raise ValueError(f"route segment {k}: a straight needs one length > 0 m; got {seg!r}")
        else:
            if len(values) != 2 or not 0 < abs(values[0]) <= 180 or values[1] < 10:
                raise ValueError(
                    f"route segment {k}: a turn needs 0 < |angle| <= 180 deg and radius >= 10 m; got {seg!r}")
        out.append((seg[0],) + values)
    return tuple(out)


def route_length(route) -> float:
    """Total length in metres of a (checked) route."""
    return float(sum(s[1] if s[0] == "straight" else math.radians(abs(s[1])) * s[2] for s in route))



def _rotation_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])



def _normal(theta: float) -> np.ndarray:
    # The right-hand direction (camera +x) in the x-z plane for heading theta; the forward
    # direction is (sin theta, cos theta): camera +z of _rotation_y(theta).
    return np.array([math.cos(theta), -math.sin(theta)])


def _segment_starts(route) -> list[tuple[float, np.ndarray, float]]:
    """``(arc length, position (x, z), heading)`` at the start of every segment, and at the end."""
    s, p, theta = 0.0, np.zeros(2), 0.0
    out = [(s, p.copy(), theta)]
    for seg in route:
        if seg[0] == "straight":
            p = p + seg[1] * np.array([math.sin(theta), math.cos(theta)])
            s += seg[1]
        else:
            sigma, radius, phi = math.copysign(1.0, seg[1]), seg[2], math.radians(abs(seg[1]))
            c = p + sigma * radius * _normal(theta)
            theta = theta + sigma * phi
            p = c - sigma * radius * _normal(theta)
            s += phi * radius
        out.append((s, p.copy(), theta))
    return out


def route_poses(route, n_frames: int, speed: float) -> np.ndarray:
    """Poses of cam0 driven along ``route`` at ``speed`` metres per frame, from the origin with
    heading +z, on the road's centre line at camera height (planar motion, yaw = the tangent).

    Args:
      route: segments (see :func:`check_route`).
      n_frames: frames, the last at arc length ``(n_frames - 1) * speed``, within the route.
      speed: metres of arc length per frame, > 0.

    Returns:
      ``(n_frames, 4, 4)`` float64 cam0_i -> world (= cam0 of frame 0).
    """
    route = check_route(route)
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1; got {n_frames}")
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed must be > 0 m per frame; got {speed}")
    total = route_length(route)
    if (n_frames - 1) * speed > total + 1e-9:
        raise ValueError(
            f"route is {total:.1f} m long, shorter than {n_frames} frames at {speed:g} m per frame")
    starts = _segment_starts(route)
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    k = 0
    for i in range(n_frames):
        s = i * speed
        while k + 1 < len(route) and s > starts[k + 1][0]:
            k += 1
        s0, p0, theta0 = starts[k]
        seg, ds = route[k], min(s - s0, route_length([route[k]]))
        if seg[0] == "straight":
            theta, p = theta0, p0 + ds * np.array([math.sin(theta0), math.cos(theta0)])
        else:
            sigma, radius = math.copysign(1.0, seg[1]), seg[2]
            c = p0 + sigma * radius * _normal(theta0)
            theta = theta0 + sigma * ds / radius
            p = c - sigma * radius * _normal(theta)
        poses[i, :3, :3] = _rotation_y(theta)
        poses[i, :3, 3] = [p[0], 0.0, p[1]]
    return poses


def plan_route(length_m: float, seed: int = 0) -> tuple[RouteSegment, ...]:
    """A street route at least ``length_m`` long (+ 20 m so that the last frame still looks down
    a street): straights of 30-55 m and turns of 60-90 degrees (radius 15-25 m) alternating
    right and left, so that it never crosses itself. Deterministic in ``seed``."""
    if not (math.isfinite(length_m) and length_m > 0):
        raise ValueError(f"length_m must be > 0; got {length_m}")
    rng = np.random.default_rng([seed, 20190618])
    route: list[RouteSegment] = []
    sign = 1.0 if rng.uniform() < 0.5 else -1.0
    need = length_m + 20.0
    while True:
        route.append(("straight", float(round(rng.uniform(30.0, 55.0), 1))))
        if route_length(route) >= need:
            break
        route.append(("turn", float(sign * round(rng.uniform(60.0, 90.0), 1)), float(round(rng.uniform(15.0, 25.0), 1))))
        sign = -sign
    return tuple(route)
