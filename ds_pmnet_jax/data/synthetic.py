"""Procedural synthetic multi-view scenes with exact ground-truth depth (numpy only).

A scene is a handful of analytic primitives -- planar patches (slanted), oriented boxes and
spheres -- in front of an infinite background wall and above an infinite floor, seen by N
pinhole cameras on an arc (or grid) around the scene centre. Every pixel's depth is the exact
nearest positive ray hit (ray-plane, box slab test, ray-sphere quadratic), in float64, stored
as float32. Colours are albedo textures defined in each primitive's own 3D frame (sums of
sinusoids, optional checkerboard) times Lambertian shading from one fixed directional light,
so a surface point has the same colour in every view.

Conventions are the package's (docs/design.md §1, ``ds_pmnet_jax.geometry``): ``K`` 3x3 for the
image as stored, pixel centres at integer ``(x, y)``, ``E`` 4x4 world->camera,
``x_cam = R X + t``, x right, y down, z forward; depth is camera z. The world frame is that of
an unjittered view 0: the scene centre is the origin, +y points down (the floor is at
``y = +floor_height``) and the cameras sit near ``z = -camera_distance`` looking along +z.
Units are arbitrary "scene units" (a camera is ~4 units from the centre by default).

Entry points: :func:`make_scene` (in memory), :func:`write_scene` (MVSNet test layout),
:func:`surface_samples` (GT surface points for fusion metrics), :func:`make_dataset` and the
CLI ``python -m ds_pmnet_jax.data.synthetic OUT_DIR --num-scenes N --seed S``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time
from dataclasses import dataclass

import numpy as np

from ds_pmnet_jax import geometry
from ds_pmnet_jax.data import io

__all__ = [
    "SceneConfig",
    "Texture",
    "flat_texture",
    "Plane",
    "Box",
    "Sphere",
    "Scene",
    "make_scene",
    "random_primitives",
    "camera_poses",
    "intrinsics",
    "cast_rays",
    "render_view",
    "pair_scores",
    "write_scene",
    "reference_sample",
    "surface_samples",
    "scene_seed",
    "make_dataset",
    "main",
]

_T_MIN = 1e-6  # smallest accepted ray parameter (= depth for camera rays), scene units


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SceneConfig:
    """Every knob of the generator. Lengths are scene units, angles degrees, colours in [0, 1].

    Image and cameras:
      height, width: image size in pixels, multiples of 8 (docs/design.md §1).
      num_views: N >= 1; view 0 is the reference at the centre of the arc/grid.
      fov_x_deg: horizontal field of view; fx = fy, principal point at the image centre
        ``((W - 1) / 2, (H - 1) / 2)``.
      camera_distance: arc radius, camera centre to the look-at point.
      view_spacing_deg: angle between neighbouring cameras on the arc/grid, as seen from the
        scene centre (baseline ``2 r sin(spacing / 2)``, 0.35 units by default).
      layout: ``"arc"`` (azimuths 0, -1, +1, -2, +2, ... spacings, with a small alternating
        elevation) or ``"grid"`` (azimuth x elevation lattice, nearest-to-centre first).
      elevation_jitter_deg: alternating elevation offset on the arc (breaks the purely
        horizontal baseline).
      position_jitter, look_at_jitter: random offsets of the camera centres and look-at points
        (uniform per axis, +-value), roll_jitter_deg: random roll about the optical axis.
    Geometry:
      num_planes, num_boxes, num_spheres: object counts.
      background_wall, wall_distance, wall_max_tilt_deg: infinite wall at ``z = wall_distance``
        behind the centre, its normal tilted by up to the given angle.
      floor, floor_height, floor_max_tilt_deg: infinite floor at ``y = floor_height``.
      object_extent: half-size (x, y, z) of the box around the origin where object centres are drawn.
      plane_max_tilt_deg: largest angle between a patch normal and the -z axis (slant).
      plane_half_extent_range, box_half_size_range, sphere_radius_range: size ranges.
      box_max_tilt_deg: box tilt away from upright (after a random yaw).
    Texture and shading:
      weak_texture_prob: probability that an object is weakly textured; at least
        ``min_weak_objects`` objects are (when there are that many objects).
      checker_prob: probability that a richly textured object (and the floor) also gets a checkerboard.
      num_sines, sine_freq_range (cycles per unit), sine_amplitude: rich texture, a sum of
        ``num_sines`` sinusoids of random direction, log-uniform frequency and colour.
      weak_num_sines, weak_freq_range, weak_amplitude: the faint variation of weak textures.
      checker_size_range, checker_contrast: checkerboard cell size and brightness step.
      ambient: ambient light fraction; shade = ambient + (1 - ambient) max(0, n . l).
      light_dir: direction towards the light (world, y down), jittered per scene by up to
        ``light_jitter_deg``.
      supersample: s x s colour rays per pixel (box-filter antialiasing); depth is always the
        single ray through the pixel centre.
      noise_std: per-view Gaussian image noise (0 = none, the default), in [0, 1] units.
      exposure_jitter: per-view exposure change: every view's linear colour is multiplied by
        ``exp(u)``, ``u`` uniform in ``+-exposure_jitter`` (0 = none, the default), as a camera
        with auto-exposure does between frames.
    Ground-truth metadata:
      depth_margin: depth_range = (min valid depth * (1 - m), max valid depth * (1 + m)).
      pair_stride, pair_depth_tol: pair scores use every ``pair_stride``-th pixel of each view;
        a point counts as seen by another view when its depth there agrees within this
        relative tolerance with that view's GT depth at the nearest pixel.
      pair_theta0_deg, pair_sigma1_deg, pair_sigma2_deg: the MVSNet score
        ``G(theta) = exp(-(theta - theta0)^2 / (2 sigma^2))``, sigma1 below theta0, sigma2 above.
      max_sources: at most this many sources per view in ``pairs``.
      seed: the scene's seed; everything random derives from ``np.random.default_rng(seed)``.
    """

    height: int = 128
    width: int = 160
    num_views: int = 7
    seed: int = 0
    # cameras
    fov_x_deg: float = 50.0
    camera_distance: float = 4.0
    view_spacing_deg: float = 5.0
    layout: str = "arc"
    elevation_jitter_deg: float = 2.0
    position_jitter: float = 0.05
    look_at_jitter: float = 0.1
    roll_jitter_deg: float = 1.0
    # geometry
    num_planes: int = 3
    num_boxes: int = 2
    num_spheres: int = 2
    background_wall: bool = True
    wall_distance: float = 2.0
    wall_max_tilt_deg: float = 15.0
    floor: bool = True
    floor_height: float = 1.2
    floor_max_tilt_deg: float = 5.0
    object_extent: tuple[float, float, float] = (1.2, 0.8, 0.9)
    plane_max_tilt_deg: float = 60.0
    plane_half_extent_range: tuple[float, float] = (0.25, 0.7)
    box_half_size_range: tuple[float, float] = (0.12, 0.35)
    box_max_tilt_deg: float = 20.0
    sphere_radius_range: tuple[float, float] = (0.18, 0.4)
    # texture and shading
    weak_texture_prob: float = 0.3
    min_weak_objects: int = 1
    checker_prob: float = 0.3
    num_sines: int = 6
    sine_freq_range: tuple[float, float] = (2.0, 8.0)
    sine_amplitude: float = 0.1
    weak_num_sines: int = 2
    weak_freq_range: tuple[float, float] = (0.3, 1.0)
    weak_amplitude: float = 0.01
    checker_size_range: tuple[float, float] = (0.15, 0.35)
    checker_contrast: float = 0.3
    ambient: float = 0.35
    light_dir: tuple[float, float, float] = (-0.3, -0.8, -0.5)
    light_jitter_deg: float = 20.0
    supersample: int = 2
    noise_std: float = 0.0
    exposure_jitter: float = 0.0
    # ground-truth metadata
    depth_margin: float = 0.05
    pair_stride: int = 4
    pair_depth_tol: float = 0.01
    pair_theta0_deg: float = 5.0
    pair_sigma1_deg: float = 1.0
    pair_sigma2_deg: float = 10.0
    max_sources: int = 10

    def __post_init__(self):
        for name in ("height", "width"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value <= 0 or value % 8:
                raise ValueError(f"SceneConfig.{name} must be a positive multiple of 8, got {value!r}")
        positive_ints = ("num_views", "supersample", "pair_stride")
        for name in positive_ints:
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"SceneConfig.{name} must be an integer >= 1, got {value!r}")
        for name in ("num_planes", "num_boxes", "num_spheres", "min_weak_objects", "num_sines",
                     "weak_num_sines", "max_sources"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"SceneConfig.{name} must be an integer >= 0, got {value!r}")
        if self.layout not in ("arc", "grid"):
            raise ValueError(f"SceneConfig.layout must be 'arc' or 'grid', got {self.layout!r}")
        if not 0.0 < self.fov_x_deg < 180.0:
            raise ValueError(f"SceneConfig.fov_x_deg must be in (0, 180), got {self.fov_x_deg}")
        if not self.camera_distance > 0:
            raise ValueError(f"SceneConfig.camera_distance must be > 0, got {self.camera_distance}")
        if not 0.0 <= self.depth_margin < 1.0:
            raise ValueError(f"SceneConfig.depth_margin must be in [0, 1), got {self.depth_margin}")
        if not 0.0 <= self.ambient <= 1.0:
            raise ValueError(f"SceneConfig.ambient must be in [0, 1], got {self.ambient}")
        if self.noise_std < 0:
            raise ValueError(f"SceneConfig.noise_std must be >= 0, got {self.noise_std}")
        if self.exposure_jitter < 0:
            raise ValueError(f"SceneConfig.exposure_jitter must be >= 0, got {self.exposure_jitter}")
        for name in ("plane_half_extent_range", "box_half_size_range", "sphere_radius_range",
                     "sine_freq_range", "weak_freq_range", "checker_size_range"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"SceneConfig.{name} must satisfy 0 < low <= high, got {(lo, hi)}")


# ---------------------------------------------------------------------------------------------
# Primitives and textures
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Texture:
    """Albedo defined on a primitive's local 3D coordinates ``q`` (so it is view-independent).

    ``albedo(q) = base_color + sum_k sine_colors[k] * sin(2 pi sine_freqs[k] . q + sine_phases[k])
    (+ checker_color on odd checker cells)``, clipped to [0, 1].

    Attributes:
      base_color: ``[3]`` RGB.
      sine_freqs: ``[S, 3]`` cycles per scene unit, in the local frame.
      sine_phases: ``[S]`` radians.
      sine_colors: ``[S, 3]`` RGB amplitudes.
      checker_size: cell edge length (0 = no checkerboard).
      checker_offset: ``[3]`` cell-grid offset in the local frame.
      checker_color: ``[3]`` RGB added on odd cells.
      kind: ``"rich"``, ``"checker"`` or ``"weak"`` (descriptive only).
    """

    base_color: np.ndarray
    sine_freqs: np.ndarray
    sine_phases: np.ndarray
    sine_colors: np.ndarray
    checker_size: float = 0.0
    checker_offset: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    checker_color: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    kind: str = "rich"

    def albedo(self, q: np.ndarray) -> np.ndarray:
        """``[M, 3]`` local points -> ``[M, 3]`` RGB albedo in [0, 1]."""
        phase = 2.0 * np.pi * (q @ self.sine_freqs.T) + self.sine_phases  # [M, S]
        color = self.base_color + np.sin(phase) @ self.sine_colors
        if self.checker_size > 0:
            cells = np.floor((q + self.checker_offset) / self.checker_size).astype(np.int64)
            odd = (cells.sum(axis=-1) % 2).astype(np.float64)
            color = color + odd[:, None] * self.checker_color
        return np.clip(color, 0.0, 1.0)


def flat_texture(color) -> Texture:
    """A uniform albedo ``color [3]`` (no variation at all)."""
    return Texture(np.asarray(color, np.float64), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)), kind="weak")


@dataclass(frozen=True, eq=False)
class Plane:
    """A planar patch (or an infinite plane when ``half_extent`` is None).

    Attributes:
      center: ``[3]`` world point on the plane (the patch centre).
      rotation: ``[3, 3]`` columns = local axes in world: in-plane ``u``, in-plane ``v``, normal.
      half_extent: ``(a, b)`` -- the patch is ``|q_u| <= a, |q_v| <= b`` -- or None (infinite).
      texture: its :class:`Texture` (local z is 0 on the plane).
    """

    center: np.ndarray
    rotation: np.ndarray
    half_extent: tuple[float, float] | None
    texture: Texture

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Ray parameters ``[M]`` of ``origin + t dirs`` (``dirs [M, 3]``); inf where missed."""
        normal = self.rotation[:, 2]
        denom = dirs @ normal
        num = (self.center - origin) @ normal
        ok = np.abs(denom) > 1e-12
        t = num / np.where(ok, denom, 1.0)
        ok &= t > _T_MIN
        if self.half_extent is not None:
            q = (origin + t[:, None] * dirs - self.center) @ self.rotation[:, :2]
            ok &= (np.abs(q[:, 0]) <= self.half_extent[0]) & (np.abs(q[:, 1]) <= self.half_extent[1])
        return np.where(ok, t, np.inf)

    def normals(self, points: np.ndarray) -> np.ndarray:
        """Unit normals ``[M, 3]`` at surface points ``[M, 3]`` (not yet facing the viewer)."""
        return np.broadcast_to(self.rotation[:, 2], points.shape)

    def to_local(self, points: np.ndarray) -> np.ndarray:
        q = (points - self.center) @ self.rotation
        q[:, 2] = 0.0  # on the plane by construction; keeps 3D checker cells from flickering
        return q


@dataclass(frozen=True, eq=False)
class Box:
    """An oriented box: ``|q_i| <= half_size[i]`` with ``q = rotation^T (X - center)``."""

    center: np.ndarray
    rotation: np.ndarray
    half_size: np.ndarray
    texture: Texture

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Slab test in the box frame; the entry parameter, or the exit one from inside."""
        o = (origin - self.center) @ self.rotation  # [3]
        d = dirs @ self.rotation  # [M, 3]
        # A zero component would give 0 * inf = nan; a tiny one gives the right +-huge bounds.
        d = np.where(np.abs(d) < 1e-15, 1e-15, d)
        t1 = (-self.half_size - o) / d
        t2 = (self.half_size - o) / d
        t_near = np.minimum(t1, t2).max(axis=-1)
        t_far = np.maximum(t1, t2).min(axis=-1)
        t = np.where(t_near > _T_MIN, t_near, t_far)
        return np.where((t_near <= t_far) & (t > _T_MIN), t, np.inf)

    def normals(self, points: np.ndarray) -> np.ndarray:
        q = (points - self.center) @ self.rotation
        axis = np.argmax(np.abs(q) / self.half_size, axis=-1)
        local = np.zeros_like(q)
        rows = np.arange(len(q))
        local[rows, axis] = np.sign(q[rows, axis])
        return local @ self.rotation.T

    def to_local(self, points: np.ndarray) -> np.ndarray:
        return (points - self.center) @ self.rotation


@dataclass(frozen=True, eq=False)
class Sphere:
    """A sphere; ``rotation`` only orients its texture frame."""

    center: np.ndarray
    radius: float
    rotation: np.ndarray
    texture: Texture

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Nearest root ``> _T_MIN`` of ``|o + t d - c|^2 = r^2`` (cancellation-free form)."""
        oc = origin - self.center
        a = np.einsum("mi,mi->m", dirs, dirs)
        half_b = dirs @ oc
        c = oc @ oc - self.radius**2
        disc = half_b**2 - a * c
        hit = disc >= 0
        sq = np.sqrt(np.where(hit, disc, 0.0))
        q = -(half_b + np.where(half_b >= 0, sq, -sq))  # same sign as -half_b, |q| maximal
        q = np.where(q == 0, 1e-300, q)
        r1, r2 = q / a, c / q
        t_lo, t_hi = np.minimum(r1, r2), np.maximum(r1, r2)
        t = np.where(t_lo > _T_MIN, t_lo, t_hi)
        return np.where(hit & (t > _T_MIN), t, np.inf)

    def normals(self, points: np.ndarray) -> np.ndarray:
        return (points - self.center) / self.radius

    def to_local(self, points: np.ndarray) -> np.ndarray:
        return (points - self.center) @ self.rotation


def cast_rays(primitives, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest positive hit of each ray among ``primitives``.

    Args:
      primitives: sequence of :class:`Plane` / :class:`Box` / :class:`Sphere`.
      origin: ``[3]`` common ray origin (a camera centre), world.
      dirs: ``[M, 3]`` ray directions (any length), world.

    Returns:
      ``(t [M], index [M])``: hit at ``origin + t * dirs``; ``t = inf`` and ``index = -1``
      where nothing is hit. Ties go to the earlier primitive.
    """
    if not primitives:
        return np.full(len(dirs), np.inf), np.full(len(dirs), -1, np.int64)
    ts = np.stack([p.intersect(origin, dirs) for p in primitives])  # [P, M]
    index = np.argmin(ts, axis=0)
    t = ts[index, np.arange(ts.shape[1])]
    return t, np.where(np.isfinite(t), index, -1)


def _shade(primitives, points, dirs, index, light_dir, ambient) -> np.ndarray:
    """Lambertian colour ``[M, 3]`` of hit points (black where ``index < 0``)."""
    color = np.zeros_like(points)
    for k, prim in enumerate(primitives):
        sel = np.nonzero(index == k)[0]
        if sel.size == 0:
            continue
        p = points[sel]
        n = prim.normals(p)
        # Two-sided surfaces: use the side facing the ray.
        n = np.where((np.einsum("mi,mi->m", n, dirs[sel]) > 0)[:, None], -n, n)
        lambert = np.clip(n @ light_dir, 0.0, None)
        shade = ambient + (1.0 - ambient) * lambert
        color[sel] = prim.texture.albedo(prim.to_local(p)) * shade[:, None]
    return color


# ---------------------------------------------------------------------------------------------
# Cameras
# ---------------------------------------------------------------------------------------------


def intrinsics(config: SceneConfig) -> np.ndarray:
    """``[3, 3]`` K: square pixels from ``fov_x_deg``, principal point at the image centre."""
    f = 0.5 * config.width / np.tan(np.deg2rad(config.fov_x_deg) / 2.0)
    return np.array([[f, 0.0, (config.width - 1) / 2.0], [0.0, f, (config.height - 1) / 2.0], [0.0, 0.0, 1.0]])


def _look_at(center: np.ndarray, target: np.ndarray, roll_rad: float = 0.0) -> np.ndarray:
    """World->camera ``[4, 4]`` for a camera at ``center`` looking at ``target``, world y down."""
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    x, y = c * x + s * y, -s * x + c * y
    E = np.eye(4)
    E[:3, :3] = np.stack([x, y, z])
    E[:3, 3] = -E[:3, :3] @ center
    return E


def _view_angles(config: SceneConfig) -> np.ndarray:
    """``[N, 2]`` (azimuth, elevation) in degrees; row 0 is (0, 0), the reference."""
    n, step = config.num_views, config.view_spacing_deg
    if config.layout == "arc":
        offsets = [0] + [s * k for k in range(1, n) for s in (-1, 1)][: n - 1]
        az = np.array(offsets, np.float64) * step
        el = np.array([0.0] + [config.elevation_jitter_deg * (1 if i % 2 else -1) for i in range(1, n)])
        return np.stack([az, el], axis=-1)
    side = int(np.ceil(np.sqrt(n))) + 1
    cells = [(i, j) for i in range(-side, side + 1) for j in range(-side, side + 1)]
    cells.sort(key=lambda ij: (ij[0] ** 2 + ij[1] ** 2, np.arctan2(ij[1], ij[0])))
    return np.array(cells[:n], np.float64) * step


def camera_poses(config: SceneConfig, rng: np.random.Generator | None = None) -> np.ndarray:
    """``[N, 4, 4]`` world->camera extrinsics on the arc/grid, looking at the scene centre.

    ``rng`` None gives the exact layout with no jitter.
    """
    angles = np.deg2rad(_view_angles(config))
    poses = []
    for az, el in angles:
        center = config.camera_distance * np.array([np.sin(az) * np.cos(el), -np.sin(el), -np.cos(az) * np.cos(el)])
        target = np.zeros(3)
        roll = 0.0
        if rng is not None:
            center = center + rng.uniform(-1, 1, 3) * config.position_jitter
            target = target + rng.uniform(-1, 1, 3) * config.look_at_jitter
            roll = np.deg2rad(rng.uniform(-1, 1) * config.roll_jitter_deg)
        poses.append(_look_at(center, target, roll))
    return np.stack(poses)


# ---------------------------------------------------------------------------------------------
# Random scene content
# ---------------------------------------------------------------------------------------------


def _rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation ``[3, 3]`` about a unit ``axis`` by ``angle`` radians."""
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def _tilted_frame(rng, normal: np.ndarray, max_tilt_deg: float) -> np.ndarray:
    """Frame ``[3, 3]`` (columns u, v, n) with n = ``normal`` tilted by <= max_tilt, random spin."""
    phi = rng.uniform(0, 2 * np.pi)
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    axis = np.cross(normal, helper)
    axis = _rotation_about(normal, phi) @ (axis / np.linalg.norm(axis))
    tilt = np.deg2rad(max_tilt_deg) * np.sqrt(rng.uniform())  # uniform over the spherical cap area
    n = _rotation_about(axis, tilt) @ normal
    u = np.cross(n, helper)
    u = _rotation_about(n, rng.uniform(0, 2 * np.pi)) @ (u / np.linalg.norm(u))
    v = np.cross(n, u)
    return np.stack([u, v, n], axis=-1)


def _log_uniform(rng, lo, hi, size):
    return np.exp(rng.uniform(np.log(lo), np.log(hi), size))


def _random_texture(rng, config: SceneConfig, kind: str, planar: bool) -> Texture:
    """A texture of ``kind`` ("rich", "checker", "weak"); ``planar`` keeps frequencies in-plane."""
    weak = kind == "weak"
    count = config.weak_num_sines if weak else config.num_sines
    lo, hi = config.weak_freq_range if weak else config.sine_freq_range
    dirs = rng.normal(size=(count, 3))
    if planar:
        dirs[:, 2] = 0.0
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True) + 1e-12
    freqs = dirs * _log_uniform(rng, lo, hi, (count, 1))
    phases = rng.uniform(0, 2 * np.pi, count)
    amp = config.weak_amplitude if weak else config.sine_amplitude
    # Mostly luminance (what matching costs see) with some chroma.
    lum = rng.choice([-1.0, 1.0], size=(count, 1))
    colors = amp * rng.uniform(0.5, 1.0, (count, 1)) * (lum + 0.5 * rng.uniform(-1, 1, (count, 3)))
    base = rng.uniform(0.3, 0.7, 3)
    checker_size = 0.0
    offset = np.zeros(3)
    checker_color = np.zeros(3)
    if kind == "checker":
        checker_size = float(rng.uniform(*config.checker_size_range))
        offset = rng.uniform(0, checker_size, 3)
        if planar:
            offset[2] = checker_size / 2  # local z == 0 sits mid-cell
        checker_color = config.checker_contrast * rng.choice([-1.0, 1.0]) * (1 + 0.3 * rng.uniform(-1, 1, 3))
        base = base + 0.5 * np.abs(checker_color) * np.sign(-checker_color)  # keep both cells in range
    return Texture(base, freqs, phases, colors, checker_size, offset, checker_color, kind)


def random_primitives(config: SceneConfig, rng: np.random.Generator) -> list:
    """The scene content: [wall], [floor], then planes, boxes, spheres (random per ``rng``)."""
    prims = []
    if config.background_wall:
        frame = _tilted_frame(rng, np.array([0.0, 0.0, -1.0]), config.wall_max_tilt_deg)
        center = np.array([0.0, 0.0, config.wall_distance])
        prims.append(Plane(center, frame, None, _random_texture(rng, config, "rich", planar=True)))
    if config.floor:
        frame = _tilted_frame(rng, np.array([0.0, -1.0, 0.0]), config.floor_max_tilt_deg)
        center = np.array([0.0, config.floor_height, 0.0])
        prims.append(Plane(center, frame, None, _random_texture(rng, config, "checker", planar=True)))

    kinds = ["plane"] * config.num_planes + ["box"] * config.num_boxes + ["sphere"] * config.num_spheres
    weak = rng.uniform(size=len(kinds)) < config.weak_texture_prob
    need = min(config.min_weak_objects, len(kinds)) - int(weak.sum())
    if need > 0:
        weak[rng.choice(np.nonzero(~weak)[0], size=need, replace=False)] = True
    checker = rng.uniform(size=len(kinds)) < config.checker_prob
    extent = np.asarray(config.object_extent, np.float64)
    for kind, is_weak, is_checker in zip(kinds, weak, checker):
        tex_kind = "weak" if is_weak else ("checker" if is_checker else "rich")
        center = rng.uniform(-1, 1, 3) * extent
        if kind == "plane":
            frame = _tilted_frame(rng, np.array([0.0, 0.0, -1.0]), config.plane_max_tilt_deg)
            half = tuple(float(h) for h in rng.uniform(*config.plane_half_extent_range, 2))
            prims.append(Plane(center, frame, half, _random_texture(rng, config, tex_kind, planar=True)))
        elif kind == "box":
            yaw = _rotation_about(np.array([0.0, 1.0, 0.0]), rng.uniform(0, np.pi / 2))
            frame = _tilted_frame(rng, np.array([0.0, -1.0, 0.0]), config.box_max_tilt_deg)
            rot = frame @ yaw
            half = rng.uniform(*config.box_half_size_range, 3)
            prims.append(Box(center, rot, half, _random_texture(rng, config, tex_kind, planar=False)))
        else:
            radius = float(rng.uniform(*config.sphere_radius_range))
            rot = _tilted_frame(rng, np.array([0.0, 0.0, 1.0]), 180.0)
            prims.append(Sphere(center, radius, rot, _random_texture(rng, config, tex_kind, planar=False)))
    return prims


# ---------------------------------------------------------------------------------------------
# Rendering
# ---------------------------------------------------------------------------------------------


def _camera_rays(K: np.ndarray, E: np.ndarray, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World rays through ``pixels [M, 2]``: ``(origin [3], dirs [M, 3])`` scaled so that the
    ray parameter equals camera-z depth (the camera-frame direction is ``K^-1 [x, y, 1]``)."""
    cam_dirs = geometry.backproject(pixels, np.ones(len(pixels)), K)  # z == 1
    cam_to_world = geometry.invert_extrinsic(E)
    return cam_to_world[:3, 3], cam_dirs @ cam_to_world[:3, :3].T


def render_view(primitives, K: np.ndarray, E: np.ndarray, height: int, width: int, *,
                light_dir=(0.0, -1.0, 0.0), ambient: float = 0.35, supersample: int = 1):
    """Ray-cast one view.

    Args:
      primitives: the scene content.
      K: ``[3, 3]``; E: ``[4, 4]`` world->camera.
      light_dir: ``[3]`` world direction towards the light (normalised here).
      supersample: ``s``: colour is the mean of an ``s x s`` grid of rays inside each pixel.

    Returns:
      ``(color [H, W, 3] float64 in [0, 1], depth [H, W] float64, index [H, W] int)``; depth is
      the exact camera-z of the hit through the pixel centre, 0 (and index -1) on a miss.
    """
    light = np.asarray(light_dir, np.float64)
    light = light / np.linalg.norm(light)
    grid = geometry.pixel_grid(height, width, dtype=np.float64).reshape(-1, 2)
    origin, dirs = _camera_rays(K, E, grid)
    t, index = cast_rays(primitives, origin, dirs)
    depth = np.where(index >= 0, t, 0.0)
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    color = np.zeros((len(grid), 3))
    for oy in offsets:
        for ox in offsets:
            if supersample == 1:
                sub_dirs, sub_t, sub_index = dirs, t, index
            else:
                _, sub_dirs = _camera_rays(K, E, grid + np.array([ox, oy]))
                sub_t, sub_index = cast_rays(primitives, origin, sub_dirs)
            points = origin + np.where(sub_index >= 0, sub_t, 0.0)[:, None] * sub_dirs
            color += _shade(primitives, points, sub_dirs, sub_index, light, ambient)
    color /= supersample**2
    return color.reshape(height, width, 3), depth.reshape(height, width), index.reshape(height, width)


# ---------------------------------------------------------------------------------------------
# View selection
# ---------------------------------------------------------------------------------------------


def pair_scores(depths: np.ndarray, K: np.ndarray, E: np.ndarray, *, stride: int = 4, depth_tol: float = 0.01,
                theta0_deg: float = 5.0, sigma1_deg: float = 1.0, sigma2_deg: float = 10.0) -> np.ndarray:
    """MVSNet view-selection scores from GT depth.

    ``score[i, j] = sum_p G(theta_p)`` over the points p back-projected from every
    ``stride``-th pixel of view i's valid depth that view j also sees (they project inside j,
    in front, and agree with j's depth at the nearest pixel within ``depth_tol`` relative);
    ``theta_p`` is the angle at p between the rays to the two camera centres and
    ``G(theta) = exp(-(theta - theta0)^2 / (2 sigma^2))``, ``sigma = sigma1`` for
    ``theta <= theta0`` else ``sigma2`` (degrees).

    Args:
      depths: ``[N, H, W]`` GT depth (0 = invalid); K: ``[N, 3, 3]``; E: ``[N, 4, 4]``.

    Returns:
      ``[N, N]`` float64 scores, zero diagonal (not symmetric in general).
    """
    n, height, width = depths.shape
    centers = geometry.invert_extrinsic(E)[:, :3, 3]
    grid = geometry.pixel_grid(height, width, dtype=np.float64)[::stride, ::stride].reshape(-1, 2)
    scores = np.zeros((n, n))
    for i in range(n):
        d = depths[i][::stride, ::stride].reshape(-1).astype(np.float64)
        keep = d > 0
        X = geometry.backproject(grid[keep], d[keep], K[i], E[i])  # [P, 3]
        for j in range(n):
            if j == i:
                continue
            pix, z = geometry.project(X, K[j], E[j])
            col = np.rint(pix[:, 0])
            row = np.rint(pix[:, 1])
            inside = (z > 0) & (col >= 0) & (col <= width - 1) & (row >= 0) & (row <= height - 1)
            dj = np.zeros_like(z)
            dj[inside] = depths[j][row[inside].astype(np.int64), col[inside].astype(np.int64)]
            seen = inside & (dj > 0) & (np.abs(dj - z) <= depth_tol * z)
            a = centers[i] - X[seen]
            b = centers[j] - X[seen]
            cos = np.einsum("pi,pi->p", a, b) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
            theta = np.rad2deg(np.arccos(np.clip(cos, -1.0, 1.0)))
            sigma = np.where(theta <= theta0_deg, sigma1_deg, sigma2_deg)
            scores[i, j] = np.exp(-((theta - theta0_deg) ** 2) / (2 * sigma**2)).sum()
    return scores


# ---------------------------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------------------------


@dataclass(eq=False)
class Scene:
    """One synthetic multi-view scene with exact ground truth.

    Attributes:
      images: ``[N, H, W, 3]`` uint8 RGB.
      depths: ``[N, H, W]`` float32 camera-z depth of the first hit, 0 where nothing is hit.
      K: ``[N, 3, 3]`` float64 intrinsics; E: ``[N, 4, 4]`` float64 world->camera.
      depth_range: ``(depth_min, depth_max)`` bracketing every valid depth with the margin.
      pairs: ``[(ref_id, [(src_id, score), ...best first]), ...]`` (pair.txt content).
      primitives: the scene content (:class:`Plane`, :class:`Box`, :class:`Sphere`).
      light_dir: ``[3]`` unit world direction towards the light.
      config: the :class:`SceneConfig` it was made from.
    """

    images: np.ndarray
    depths: np.ndarray
    K: np.ndarray
    E: np.ndarray
    depth_range: tuple[float, float]
    pairs: list
    primitives: list
    light_dir: np.ndarray
    config: SceneConfig


def make_scene(config_or_seed: SceneConfig | int = 0, *, primitives=None, extrinsics=None) -> Scene:
    """Generate a scene (deterministic given the config, which holds the seed).

    Args:
      config_or_seed: a :class:`SceneConfig`, or an int seed for the default config.
      primitives: optional explicit content (replaces the random primitives).
      extrinsics: optional ``[N, 4, 4]`` world->camera poses (replaces the random cameras;
        N overrides ``config.num_views``).

    Returns:
      :class:`Scene`.

    Raises:
      ValueError: no pixel of any view hits a surface (no depth range can be formed).
    """
    config = config_or_seed if isinstance(config_or_seed, SceneConfig) else SceneConfig(seed=int(config_or_seed))
    rng = np.random.default_rng(config.seed)
    # Independent streams, so changing e.g. the camera jitter does not reshuffle the content.
    # (spawn(5)'s first four children are spawn(4)'s: the exposure stream changes no older scene.)
    rng_cams, rng_content, rng_light, rng_noise, rng_exposure = rng.spawn(5)
    E = camera_poses(config, rng_cams) if extrinsics is None else np.asarray(extrinsics, np.float64)
    if E.ndim != 3 or E.shape[1:] != (4, 4):
        raise ValueError(f"extrinsics must be [N, 4, 4], got {E.shape}")
    content = random_primitives(config, rng_content) if primitives is None else list(primitives)
    light = np.asarray(config.light_dir, np.float64)
    light = light / np.linalg.norm(light)
    if config.light_jitter_deg > 0:
        axis = np.cross(light, rng_light.normal(size=3))
        light = _rotation_about(axis, np.deg2rad(config.light_jitter_deg) * rng_light.uniform()) @ light
    n = len(E)
    K = np.broadcast_to(intrinsics(config), (n, 3, 3)).copy()
    images = np.zeros((n, config.height, config.width, 3), np.uint8)
    depths = np.zeros((n, config.height, config.width), np.float32)
    gains = np.exp(rng_exposure.uniform(-config.exposure_jitter, config.exposure_jitter, n))
    for v in range(n):
        color, depth, _ = render_view(content, K[v], E[v], config.height, config.width, light_dir=light,
                                      ambient=config.ambient, supersample=config.supersample)
        if config.exposure_jitter > 0:
            color = color * gains[v]
        if config.noise_std > 0:
            color = color + rng_noise.normal(scale=config.noise_std, size=color.shape)
        images[v] = np.rint(np.clip(color, 0.0, 1.0) * 255.0).astype(np.uint8)
        depths[v] = depth.astype(np.float32)
    valid = depths[depths > 0]
    if valid.size == 0:
        raise ValueError("make_scene: no ray hits any surface; cannot form a depth range")
    depth_range = (float(valid.min()) * (1 - config.depth_margin), float(valid.max()) * (1 + config.depth_margin))
    scores = pair_scores(depths, K, E, stride=config.pair_stride, depth_tol=config.pair_depth_tol,
                         theta0_deg=config.pair_theta0_deg, sigma1_deg=config.pair_sigma1_deg,
                         sigma2_deg=config.pair_sigma2_deg)
    pairs = io.pairs_from_scores(scores, config.max_sources)
    return Scene(images, depths, K, E, depth_range, pairs, content, light, config)


def write_scene(scene: Scene, out_dir) -> pathlib.Path:
    """Write the MVSNet test layout: ``images/{id:08d}.png`` (lossless), ``cams/{id:08d}_cam.txt``
    (last line ``DEPTH_MIN DEPTH_MAX``), ``pair.txt`` and ``depth_gt/{id:08d}.pfm``.

    Returns:
      ``out_dir`` as a path.
    """
    out = pathlib.Path(out_dir)
    for sub in ("images", "cams", "depth_gt"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    dmin, dmax = scene.depth_range
    for v in range(len(scene.images)):
        io.write_image(out / "images" / f"{v:08d}.png", scene.images[v])
        io.write_cam(out / "cams" / f"{v:08d}_cam.txt", scene.E[v], scene.K[v], dmin, dmax)
        io.write_pfm(out / "depth_gt" / f"{v:08d}.pfm", scene.depths[v])
    io.write_pair(out / "pair.txt", scene.pairs)
    return out


def reference_sample(scene: Scene, ref_id: int = 0, num_views: int = 3) -> dict:
    """One training or inference sample of ``scene`` in memory, without the file round trip:
    view ``ref_id`` and its ``num_views - 1`` best sources of ``scene.pairs``.

    Returns numpy arrays: ``images [V, H, W, 3]`` float32 in [0, 1], ``K [V, 3, 3]``, ``E [V, 4,
    4]``, ``depth_range [2]`` float32, ``depth_gt [H, W]`` float32 (exact), ``mask [H, W]`` (GT
    inside the depth range) and ``view_ids [V]``.
    """
    sources = [s for s, _ in dict(scene.pairs)[ref_id]][: num_views - 1]
    if len(sources) < num_views - 1:
        raise ValueError(f"reference_sample: view {ref_id} has {len(sources)} sources, {num_views - 1} asked")
    ids = [ref_id] + sources
    gt = scene.depths[ref_id].astype(np.float32)
    dmin, dmax = scene.depth_range
    return {"images": scene.images[ids].astype(np.float32) / 255.0, "K": scene.K[ids].astype(np.float32),
            "E": scene.E[ids].astype(np.float32), "depth_range": np.array([dmin, dmax], np.float32),
            "depth_gt": gt, "mask": (gt >= dmin) & (gt <= dmax), "view_ids": np.asarray(ids)}


def surface_samples(scene: Scene, *, spacing: float | None = None, count: int | None = None, seed: int = 0,
                    with_colors: bool = False):
    """Ground-truth surface points: every view's valid GT depth back-projected to world.

    Args:
      spacing: if given, keep one random point per cubic voxel of this edge (scene units).
      count: if given, then keep at most this many points, drawn without replacement.
      seed: seed of the random choices.
      with_colors: also return the pixels' colours.

    Returns:
      ``points [P, 3]`` float64 world (and ``colors [P, 3]`` uint8 with ``with_colors``).
    """
    n, height, width = scene.depths.shape
    grid = geometry.pixel_grid(height, width, dtype=np.float64)
    points, colors = [], []
    for v in range(n):
        valid = scene.depths[v] > 0
        points.append(geometry.backproject(grid[valid], scene.depths[v][valid].astype(np.float64), scene.K[v],
                                           scene.E[v]))
        colors.append(scene.images[v][valid])
    points = np.concatenate(points)
    colors = np.concatenate(colors)
    rng = np.random.default_rng(seed)
    if spacing is not None:
        if not spacing > 0:
            raise ValueError(f"surface_samples: spacing must be > 0, got {spacing}")
        order = rng.permutation(len(points))
        voxels = np.floor(points[order] / spacing).astype(np.int64)
        _, first = np.unique(voxels, axis=0, return_index=True)
        keep = np.sort(order[first])
        points, colors = points[keep], colors[keep]
    if count is not None and count < len(points):
        keep = np.sort(rng.choice(len(points), size=int(count), replace=False))
        points, colors = points[keep], colors[keep]
    return (points, colors) if with_colors else points


# ---------------------------------------------------------------------------------------------
# Data sets and CLI
# ---------------------------------------------------------------------------------------------


def scene_seed(seed: int, index: int) -> int:
    """The seed of scene ``index`` in a data set made with ``seed`` (a SeedSequence hash)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


def make_dataset(out_root, num_scenes: int, seed: int = 0, config: SceneConfig | None = None, *,
                 progress: bool = False) -> list[pathlib.Path]:
    """Write ``scene_{k:04d}/`` folders (see :func:`write_scene`) for k < ``num_scenes``.

    Scene k uses ``config`` with ``seed = scene_seed(seed, k)``. Also writes ``scene_list.txt``
    (one folder name per line) and ``synthetic_config.json`` (the config and the scene seeds).
    Everything is written into a hidden sibling ``.NAME.partial`` and renamed into place at the
    end, so an interrupted run leaves no half-written set, and a rerun starts over.

    Returns:
      The scene folders.

    Raises:
      ValueError: ``out_root`` exists and is not an empty folder (stale scenes would mix with
        the new ones).
    """
    config = SceneConfig() if config is None else config
    root = pathlib.Path(out_root)
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise ValueError(f"{root}: exists and is not an empty folder; synthetic scenes are written into a new or "
                         "empty folder (remove it, or choose another)")
    indices = range(int(num_scenes))
    if progress:
        from tqdm import tqdm  # only the CLI needs it

        indices = tqdm(indices, desc="synthetic scenes", unit="scene")
    dirs, seeds = [], []
    with io.staged_folder(root) as staged:
        for k in indices:
            seeds.append(scene_seed(seed, k))
            scene = make_scene(dataclasses.replace(config, seed=seeds[-1]))
            dirs.append(write_scene(scene, staged / f"scene_{k:04d}").name)
        (staged / "scene_list.txt").write_text("".join(f"{d}\n" for d in dirs))
        meta = {"seed": int(seed), "num_scenes": int(num_scenes), "config": dataclasses.asdict(config),
                "scene_seeds": seeds}
        (staged / "synthetic_config.json").write_text(json.dumps(meta, indent=1) + "\n")
    return [root / d for d in dirs]


def main(argv=None) -> int:
    """CLI: ``python -m ds_pmnet_jax.data.synthetic OUT_DIR --num-scenes N --seed S --height H --width W``."""
    parser = argparse.ArgumentParser(description="Write procedural synthetic MVS scenes (MVSNet test layout).")
    parser.add_argument("out_dir")
    parser.add_argument("--num-scenes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--height", type=int, default=SceneConfig.height)
    parser.add_argument("--width", type=int, default=SceneConfig.width)
    parser.add_argument("--num-views", type=int, default=SceneConfig.num_views)
    args = parser.parse_args(argv)
    try:
        config = SceneConfig(height=args.height, width=args.width, num_views=args.num_views)
    except ValueError as e:
        parser.error(str(e))
    start = time.perf_counter()
    try:
        make_dataset(args.out_dir, args.num_scenes, args.seed, config, progress=True)
    except ValueError as e:
        parser.exit(2, f"{parser.prog}: error: {e}\n")
    elapsed = time.perf_counter() - start
    print(f"wrote {args.num_scenes} scenes x {config.num_views} views to {args.out_dir} in {elapsed:.1f} s",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
