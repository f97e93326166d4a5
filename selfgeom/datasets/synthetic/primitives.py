"""Analytic primitives and their exact, vectorised ray intersection (float64).

World frame: metres, z up. A ray is ``origin + t * direction``; directions are *not* normalised.
Camera rays use the direction whose camera-frame z component is 1, so the hit parameter ``t`` is
the z-depth itself (no division by a cosine).

Every primitive has a rigid local frame (``centre``, ``rotation`` = world_from_local, columns are
the local axes in world coordinates) and a size triple ``size``:

- ``quad``: rectangle in the local xy plane, half extents ``(hx, hy, 0)``, two-sided.
- ``box``: oriented box, half extents ``(hx, hy, hz)``.
- ``sphere``: radius ``(r, r, r)`` (the frame only orients its texture).
- ``cylinder``: capped cylinder along local z, ``(r, r, half_height)``.

Intersections are two-sided (a ray hits a surface from either side). All rays are tested against
all primitives of a kind at once, in ray chunks that bound the ``(rays, primitives)``
temporaries; for rays sharing one origin (camera rays), primitives whose bounding sphere lies
outside the rays' cone are culled first (conservatively: culling never changes a hit). Dot
products on the hit path are written out component-wise (no BLAS), so depth does not depend on
matmul kernels or thread counts.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from typing import Literal

import torch

from selfgeom.errors import ShapeError

logger = logging.getLogger(__name__)

__all__ = [
    "PRIMITIVE_KINDS",
    "PrimitiveGroup",
    "PrimitiveKind",
    "PrimitiveSet",
    "PrimitiveSpec",
    "RayHits",
    "SurfaceSamples",
    "build_primitive_set",
    "cast_rays",
    "sample_surface",
    "signed_distance",
]

PrimitiveKind = Literal["quad", "box", "sphere", "cylinder"]
PRIMITIVE_KINDS: tuple[PrimitiveKind, ...] = ("quad", "box", "sphere", "cylinder")

_MAX_PAIRS_PER_CHUNK = 1 << 14
"""Rays x primitives evaluated at once: the ``(N, P)`` float64 temporaries (128 kB) stay in cache
and below torch's intra-op grain size (32768 elements)."""


@dataclasses.dataclass(frozen=True)
class PrimitiveSpec:
    """One primitive as plain Python numbers (the builder's input)."""

    kind: PrimitiveKind
    centre: tuple[float, float, float]
    rotation: tuple[tuple[float, float, float], ...]
    """world_from_local, 3x3 row-major; columns are the local axes."""
    size: tuple[float, float, float]
    object_id: int
    material_id: int


@dataclasses.dataclass(frozen=True)
class PrimitiveGroup:
    """All primitives of one kind as tensors (``P`` primitives)."""

    kind: PrimitiveKind
    centre: torch.Tensor
    """``(P, 3)`` float64."""
    rotation: torch.Tensor
    """``(P, 3, 3)`` float64, world_from_local."""
    size: torch.Tensor
    """``(P, 3)`` float64."""
    prim_id: torch.Tensor
    """``(P,)`` int64, index into the scene-wide primitive list."""
    object_id: torch.Tensor
    """``(P,)`` int64."""
    material_id: torch.Tensor
    """``(P,)`` int64."""

    @property
    def count(self) -> int:
        return int(self.centre.shape[0])


@dataclasses.dataclass(frozen=True)
class PrimitiveSet:
    """The scene's primitives, grouped by kind (groups in :data:`PRIMITIVE_KINDS` order)."""

    groups: tuple[PrimitiveGroup, ...]
    specs: tuple[PrimitiveSpec, ...]
    """The primitives in ``prim_id`` order."""

    @property
    def count(self) -> int:
        return len(self.specs)


@dataclasses.dataclass(frozen=True)
class RayHits:
    """Nearest hit per ray (``N`` rays). Misses have ``t = inf`` and ids ``-1``."""

    t: torch.Tensor
    """``(N,)`` float64 ray parameter (z-depth for camera rays)."""
    prim_id: torch.Tensor
    """``(N,)`` int64."""
    point_world: torch.Tensor
    """``(N, 3)`` float64 hit points (0 for misses)."""
    point_local: torch.Tensor
    """``(N, 3)`` float64 hit points in the hit primitive's local frame (0 for misses)."""
    normal_world: torch.Tensor
    """``(N, 3)`` float64 unit normals facing the ray origin (0 for misses)."""
    object_id: torch.Tensor
    """``(N,)`` int64."""
    material_id: torch.Tensor
    """``(N,)`` int64."""

    @property
    def hit(self) -> torch.Tensor:
        """``(N,)`` bool."""
        return self.prim_id >= 0


@dataclasses.dataclass(frozen=True)
class SurfaceSamples:
    """Points sampled uniformly by area on the primitives' surfaces."""

    points_world: torch.Tensor
    """``(M, 3)`` float64."""
    normals_world: torch.Tensor
    """``(M, 3)`` float64 outward normals (``+z`` local for quads)."""
    prim_id: torch.Tensor
    """``(M,)`` int64."""


def build_primitive_set(specs: Sequence[PrimitiveSpec]) -> PrimitiveSet:
    """Pack primitive specs into per-kind tensors; ``prim_id`` is the position in ``specs``.

    Raises:
        ShapeError: for a non-orthonormal rotation or a non-positive size.
    """
    groups = []
    for kind in PRIMITIVE_KINDS:
        idx = [i for i, s in enumerate(specs) if s.kind == kind]
        centre = torch.tensor([specs[i].centre for i in idx], dtype=torch.float64).reshape(-1, 3)
        rotation = torch.tensor([specs[i].rotation for i in idx], dtype=torch.float64).reshape(-1, 3, 3)
        size = torch.tensor([specs[i].size for i in idx], dtype=torch.float64).reshape(-1, 3)
        if len(idx):
            ortho = (rotation.transpose(1, 2) @ rotation - torch.eye(3, dtype=torch.float64)).abs().amax()
            if ortho > 1e-9 or (torch.linalg.det(rotation) < 0).any():
                raise ShapeError(f"{kind} rotations must be proper rotations (error {float(ortho):.2e})")
            positive = size[:, :2] if kind == "quad" else size
            if (positive <= 0).any():
                raise ShapeError(f"{kind} sizes must be positive, got {size.tolist()}")
        groups.append(
            PrimitiveGroup(
                kind=kind,
                centre=centre,
                rotation=rotation,
                size=size,
                prim_id=torch.tensor(idx, dtype=torch.int64),
                object_id=torch.tensor([specs[i].object_id for i in idx], dtype=torch.int64),
                material_id=torch.tensor([specs[i].material_id for i in idx], dtype=torch.int64),
            )
        )
    return PrimitiveSet(groups=tuple(groups), specs=tuple(specs))


# --------------------------------------------------------------------------- local frames


def _local_components(
    rotation: torch.Tensor, centre: torch.Tensor, x: torch.Tensor, *, is_point: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Local-frame components ``(R^T x - R^T c)_k`` (points) or ``(R^T x)_k`` (directions).

    ``rotation`` ``(P, 3, 3)``, ``centre`` ``(P, 3)``, ``x`` ``(N, 3)``; returns three ``(N, P)``.
    """
    R = rotation  # local_k = sum_m R[m, k] * x_m
    cols = [x[:, m : m + 1] for m in range(3)]
    out = []
    for k in range(3):
        v = cols[0] * R[None, :, 0, k] + cols[1] * R[None, :, 1, k] + cols[2] * R[None, :, 2, k]
        if is_point:
            v = v - (
                centre[None, :, 0] * R[None, :, 0, k]
                + centre[None, :, 1] * R[None, :, 1, k]
                + centre[None, :, 2] * R[None, :, 2, k]
            )
        out.append(v)
    return out[0], out[1], out[2]


def _bounding_radius(group: PrimitiveGroup) -> torch.Tensor:
    """``(P,)`` radius of a sphere around ``centre`` that contains the primitive."""
    s = group.size
    if group.kind == "sphere":
        return s[:, 0]
    if group.kind == "cylinder":
        return torch.sqrt(s[:, 0] * s[:, 0] + s[:, 2] * s[:, 2])
    return torch.sqrt(s[:, 0] * s[:, 0] + s[:, 1] * s[:, 1] + s[:, 2] * s[:, 2])


def _ray_cone(directions: torch.Tensor) -> tuple[torch.Tensor, float, float] | None:
    """Axis ``(3,)`` and (cos, sin) of the half-angle of a cone containing all directions.

    ``None`` when the directions have no usable mean (e.g. they point everywhere).
    """
    u = directions / torch.sqrt(directions[:, 0:1] ** 2 + directions[:, 1:2] ** 2 + directions[:, 2:3] ** 2)
    axis = u.sum(0)
    norm = float(torch.sqrt((axis * axis).sum()))
    if not math.isfinite(norm) or norm < 1e-6 * u.shape[0]:
        return None
    cos_cone = float((u @ (axis / norm)).min()) - 1e-6
    if not math.isfinite(cos_cone):
        return None
    return axis / norm, cos_cone, math.sqrt(max(0.0, 1.0 - cos_cone * cos_cone))


def _cone_cull(group: PrimitiveGroup, origin: torch.Tensor, cone: tuple[torch.Tensor, float, float]) -> torch.Tensor:
    """Indices of the primitives whose bounding sphere meets the ray cone from ``origin`` ``(3,)``.

    Conservative (radii inflated, angles loosened), so culling never changes a hit.
    """
    axis, cos_cone, sin_cone = cone
    v = group.centre - origin
    dist = torch.sqrt((v * v).sum(1))
    rho = _bounding_radius(group) * (1.0 + 1e-6) + 1e-6
    inside = dist <= rho
    sin_a = (rho / dist).clamp(max=1.0)
    cos_a = torch.sqrt(1.0 - sin_a * sin_a)
    cos_phi = (v @ axis) / dist
    wide = cos_cone < -cos_a  # cone half-angle + sphere half-angle exceed pi
    keep = inside | wide | (cos_phi >= cos_cone * cos_a - sin_cone * sin_a - 1e-9)
    return torch.nonzero(keep).flatten()


def _gather_to_local(group: PrimitiveGroup, which: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``R_k^T (x - c_k)`` with one primitive index ``which`` (``(N,)``) per point ``x`` (``(N, 3)``)."""
    R = group.rotation[which]
    v = x - group.centre[which]
    comps = [v[:, 0] * R[:, 0, k] + v[:, 1] * R[:, 1, k] + v[:, 2] * R[:, 2, k] for k in range(3)]
    return torch.stack(comps, dim=-1)


def _gather_to_world(group: PrimitiveGroup, which: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``R_k v`` for local directions ``v`` (``(N, 3)``)."""
    R = group.rotation[which]
    comps = [R[:, k, 0] * v[:, 0] + R[:, k, 1] * v[:, 1] + R[:, k, 2] * v[:, 2] for k in range(3)]
    return torch.stack(comps, dim=-1)


# --------------------------------------------------------------------------- intersections
# Each takes local origin and direction components (three (N, P) or (1, P) tensors each) and
# the size triple (three (P,) tensors); returns t (N, P) with inf for a miss. Divisions by a zero
# direction component give +-inf or NaN, which fail every comparison, i.e. count as misses.

_INF = math.inf
Vec = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


def _stable_roots(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Roots ``t0 <= t1`` of ``a t^2 + 2 b t + c = 0`` without cancellation, and where they are real."""
    disc = b * b - a * c
    real = disc >= 0
    sq = torch.sqrt(disc.clamp_min(0.0))
    q = -(b + torch.copysign(sq, b))
    r0 = q / a
    r1 = c / q
    return torch.fmin(r0, r1), torch.fmax(r0, r1), real


def _t_quad(o: Vec, d: Vec, size: Vec, t_min: float) -> torch.Tensor:
    t = -o[2] / d[2]
    ok = (t > t_min) & ((o[0] + t * d[0]).abs() <= size[0]) & ((o[1] + t * d[1]).abs() <= size[1])
    return t.masked_fill_(~ok, _INF)


def _slab(o: torch.Tensor, d: torch.Tensor, half: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Entry and exit ``t`` of the slab ``|x| <= half`` along one axis."""
    inv = 1.0 / d  # +-inf on axis-parallel rays; 0 * inf gives NaN, which fmin/fmax skip
    t1 = (-half - o) * inv
    t2 = (half - o) * inv
    return torch.fmin(t1, t2), torch.fmax(t1, t2)


def _t_box(o: Vec, d: Vec, size: Vec, t_min: float) -> torch.Tensor:
    t_near, t_far = _slab(o[0], d[0], size[0])
    for k in (1, 2):
        lo, hi = _slab(o[k], d[k], size[k])
        t_near, t_far = torch.fmax(t_near, lo), torch.fmin(t_far, hi)
    ok = (t_far >= t_near) & (t_far > t_min)
    t = torch.where(t_near > t_min, t_near, t_far)
    return t.masked_fill_(~ok, _INF)


def _t_sphere(o: Vec, d: Vec, size: Vec, t_min: float) -> torch.Tensor:
    r = size[0]
    a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    b = o[0] * d[0] + o[1] * d[1] + o[2] * d[2]
    c = o[0] * o[0] + o[1] * o[1] + o[2] * o[2] - r * r
    t0, t1, real = _stable_roots(a, b, c)
    t = torch.where(t0 > t_min, t0, t1)
    return t.masked_fill_(~(real & (t > t_min)), _INF)


def _t_cylinder(o: Vec, d: Vec, size: Vec, t_min: float) -> torch.Tensor:
    r, h = size[0], size[2]
    a = d[0] * d[0] + d[1] * d[1]
    b = o[0] * d[0] + o[1] * d[1]
    c = o[0] * o[0] + o[1] * o[1] - r * r
    t0, t1, real = _stable_roots(a, b, c)
    best = torch.full_like(t0, _INF)
    for tl in (t0, t1):
        ok = real & (tl > t_min) & ((o[2] + tl * d[2]).abs() <= h)
        best = torch.fmin(best, tl.masked_fill(~ok, _INF))
    for sign in (-1.0, 1.0):
        tc = (sign * h - o[2]) / d[2]
        x = o[0] + tc * d[0]
        y = o[1] + tc * d[1]
        ok = (tc > t_min) & (x * x + y * y <= r * r)
        best = torch.fmin(best, tc.masked_fill_(~ok, _INF))
    return best


_T_FUNCS = {"quad": _t_quad, "box": _t_box, "sphere": _t_sphere, "cylinder": _t_cylinder}


def _local_normal(kind: PrimitiveKind, p: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """Outward unit normal in the local frame at local surface points ``p`` (``(N, 3)``)."""
    if kind == "quad":
        n = torch.zeros_like(p)
        n[:, 2] = 1.0
        return n
    if kind == "sphere":
        return p / size[:, :1]
    if kind == "box":
        rel = p.abs() / size
        axis = rel.argmax(dim=1)
        n = torch.zeros_like(p)
        rows = torch.arange(p.shape[0])
        n[rows, axis] = torch.sign(p[rows, axis])
        return n
    # cylinder: cap if the point is nearer the cap plane than the lateral surface
    radial = torch.sqrt(p[:, 0] * p[:, 0] + p[:, 1] * p[:, 1])
    on_cap = (p[:, 2].abs() - size[:, 2]).abs() < (radial - size[:, 0]).abs()
    safe_r = torch.where(radial > 0, radial, torch.ones_like(radial))
    lateral = torch.stack([p[:, 0] / safe_r, p[:, 1] / safe_r, torch.zeros_like(radial)], dim=1)
    cap = torch.zeros_like(p)
    cap[:, 2] = torch.sign(p[:, 2])
    return torch.where(on_cap[:, None], cap, lateral)


def cast_rays(
    prims: PrimitiveSet,
    origins: torch.Tensor,
    directions: torch.Tensor,
    *,
    t_min: float = 1e-6,
    max_pairs: int = _MAX_PAIRS_PER_CHUNK,
) -> RayHits:
    """Nearest intersection of every ray with the scene.

    Args:
        prims: the scene primitives.
        origins: ``(N, 3)`` or ``(1, 3)`` (one origin shared by all rays), float64, world frame.
        directions: ``(N, 3)`` float64, world frame, not necessarily unit.
        t_min: hits at ``t <= t_min`` are ignored (near plane, in units of ``t``).
        max_pairs: rays x primitives evaluated per chunk (bounds memory).

    Returns:
        The nearest hit per ray; the normal faces the ray origin.
    """
    if directions.ndim != 2 or directions.shape[1] != 3:
        raise ShapeError(f"directions must have shape (N, 3), got {tuple(directions.shape)}")
    if origins.ndim != 2 or origins.shape[1] != 3 or origins.shape[0] not in (1, directions.shape[0]):
        raise ShapeError(f"origins must have shape (N, 3) or (1, 3), got {tuple(origins.shape)}")
    if directions.dtype != torch.float64 or origins.dtype != torch.float64:
        raise ShapeError("cast_rays needs float64 origins and directions")
    n = directions.shape[0]
    t_best = torch.full((n,), _INF, dtype=torch.float64)
    group_best = torch.full((n,), -1, dtype=torch.int64)
    index_best = torch.full((n,), -1, dtype=torch.int64)
    shared_origin = origins.shape[0] == 1
    cone = _ray_cone(directions) if shared_origin and n > 1 else None
    for g, group in enumerate(prims.groups):
        if group.count == 0:
            continue
        keep = _cone_cull(group, origins[0], cone) if cone is not None else torch.arange(group.count)
        if keep.numel() == 0:
            continue
        rotation, centre, size3 = group.rotation[keep], group.centre[keep], group.size[keep]
        func = _T_FUNCS[group.kind]
        size = (size3[:, 0], size3[:, 1], size3[:, 2])
        chunk = max(64, max_pairs // keep.numel())
        o_shared = _local_components(rotation, centre, origins, is_point=True) if shared_origin else None
        for start in range(0, n, chunk):
            sl = slice(start, min(n, start + chunk))
            d_l = _local_components(rotation, centre, directions[sl], is_point=False)
            o_l = o_shared if o_shared is not None else _local_components(rotation, centre, origins[sl], is_point=True)
            t = func(o_l, d_l, size, t_min)
            t_min_p, idx = t.min(dim=1)
            better = t_min_p < t_best[sl]
            t_best[sl] = torch.where(better, t_min_p, t_best[sl])
            group_best[sl] = torch.where(better, g, group_best[sl])
            index_best[sl] = torch.where(better, keep[idx], index_best[sl])
    return _surface_at(prims, origins, directions, t_best, group_best, index_best)


def _surface_at(
    prims: PrimitiveSet,
    origins: torch.Tensor,
    directions: torch.Tensor,
    t: torch.Tensor,
    group_idx: torch.Tensor,
    index: torch.Tensor,
) -> RayHits:
    n = t.shape[0]
    hit = group_idx >= 0
    t_safe = torch.where(hit, t, torch.zeros_like(t))
    point = origins + t_safe[:, None] * directions
    point = torch.where(hit[:, None], point, torch.zeros_like(point))
    point_local = torch.zeros((n, 3), dtype=torch.float64)
    normal = torch.zeros((n, 3), dtype=torch.float64)
    prim_id = torch.full((n,), -1, dtype=torch.int64)
    object_id = torch.full((n,), -1, dtype=torch.int64)
    material_id = torch.full((n,), -1, dtype=torch.int64)
    for g, group in enumerate(prims.groups):
        rows = torch.nonzero(group_idx == g).flatten()
        if rows.numel() == 0:
            continue
        which = index[rows]
        p_l = _gather_to_local(group, which, point[rows])
        n_w = _gather_to_world(group, which, _local_normal(group.kind, p_l, group.size[which]))
        point_local[rows] = p_l
        normal[rows] = n_w
        prim_id[rows] = group.prim_id[which]
        object_id[rows] = group.object_id[which]
        material_id[rows] = group.material_id[which]
    facing = (normal * directions).sum(dim=1)
    normal = torch.where((facing > 0)[:, None], -normal, normal)
    return RayHits(
        t=t,
        prim_id=prim_id,
        point_world=point,
        point_local=point_local,
        normal_world=normal,
        object_id=object_id,
        material_id=material_id,
    )


# --------------------------------------------------------------------------- distances


def signed_distance(prims: PrimitiveSet, points: torch.Tensor) -> torch.Tensor:
    """Exact signed distance from points to each primitive (negative inside solids).

    Quads are surfaces: their distance is unsigned.

    Args:
        points: ``(N, 3)`` float64, world frame.

    Returns:
        ``(N, P_total)`` float64, columns in ``prim_id`` order.
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise ShapeError(f"points must have shape (N, 3), got {tuple(points.shape)}")
    out = torch.empty((points.shape[0], prims.count), dtype=torch.float64)
    for group in prims.groups:
        if group.count == 0:
            continue
        q = torch.stack(
            _local_components(group.rotation, group.centre, points.to(torch.float64), is_point=True), dim=-1
        )
        s = group.size[None]
        if group.kind == "quad":
            dx = (q[..., 0].abs() - s[..., 0]).clamp_min(0)
            dy = (q[..., 1].abs() - s[..., 1]).clamp_min(0)
            dist = torch.sqrt(dx * dx + dy * dy + q[..., 2] * q[..., 2])
        elif group.kind == "box":
            e = q.abs() - s
            outside = e.clamp_min(0)
            dist = torch.sqrt((outside * outside).sum(-1)) + e.amax(-1).clamp_max(0)
        elif group.kind == "sphere":
            dist = torch.sqrt((q * q).sum(-1)) - s[..., 0]
        else:
            radial = torch.sqrt(q[..., 0] * q[..., 0] + q[..., 1] * q[..., 1]) - s[..., 0]
            axial = q[..., 2].abs() - s[..., 2]
            e = torch.stack([radial, axial], dim=-1)
            outside = e.clamp_min(0)
            dist = torch.sqrt((outside * outside).sum(-1)) + e.amax(-1).clamp_max(0)
        out[:, group.prim_id] = dist
    return out


# --------------------------------------------------------------------------- surface sampling


def _patches(
    prims: PrimitiveSet,
) -> list[tuple[str, int, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | float]]:
    """Flat surface patches: (patch kind, prim id, centre, world_from_local, size, area).

    Box faces become quads and cylinder caps discs, so every patch is sampled by one rule.
    """
    out = []
    for group in prims.groups:
        for k in range(group.count):
            c, R, s, pid = group.centre[k], group.rotation[k], group.size[k], int(group.prim_id[k])
            if group.kind == "quad":
                out.append(("quad", pid, c, R, s, 4 * s[0] * s[1]))
            elif group.kind == "sphere":
                out.append(("sphere", pid, c, R, s, 4 * math.pi * s[0] ** 2))
            elif group.kind == "box":
                for axis in range(3):
                    a, b = [i for i in range(3) if i != axis]
                    for sign in (-1.0, 1.0):
                        normal = sign * R[:, axis]
                        cols = torch.stack([R[:, a], torch.linalg.cross(normal, R[:, a]), normal], dim=1)
                        face_size = torch.stack([s[a], s[b], s.new_zeros(())])
                        out.append(("quad", pid, c + sign * s[axis] * R[:, axis], cols, face_size, 4 * s[a] * s[b]))
            else:
                r, h = s[0], s[2]
                out.append(("lateral", pid, c, R, s, 2 * math.pi * r * 2 * h))
                for sign in (-1.0, 1.0):
                    cols = torch.stack([R[:, 0], R[:, 1] * sign, R[:, 2] * sign], dim=1)
                    out.append(("disc", pid, c + sign * h * R[:, 2], cols, s, math.pi * r * r))
    return out


def sample_surface(prims: PrimitiveSet, n_points: int, generator: torch.Generator) -> SurfaceSamples:
    """``n_points`` points uniform by area over all primitive surfaces (seeded by ``generator``)."""
    patches = _patches(prims)
    if n_points <= 0 or not patches:
        empty = torch.zeros((0, 3), dtype=torch.float64)
        return SurfaceSamples(empty, empty.clone(), torch.zeros((0,), dtype=torch.int64))
    areas = torch.tensor([float(p[5]) for p in patches], dtype=torch.float64)
    which = torch.multinomial(areas, n_points, replacement=True, generator=generator)
    which = torch.sort(which).values
    u = torch.rand((n_points, 2), dtype=torch.float64, generator=generator)
    counts = torch.bincount(which, minlength=len(patches)).tolist()
    pts, nrm, pid = [], [], []
    start = 0
    for (kind, prim, c, R, s, _), cnt in zip(patches, counts):
        if cnt == 0:
            continue
        uu = u[start : start + cnt]
        start += cnt
        if kind == "quad":
            local = torch.stack(
                [(2 * uu[:, 0] - 1) * s[0], (2 * uu[:, 1] - 1) * s[1], torch.zeros(cnt, dtype=torch.float64)], 1
            )
            n_local = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(cnt, 3)
        elif kind == "disc":
            rad = s[0] * torch.sqrt(uu[:, 0])
            phi = 2 * math.pi * uu[:, 1]
            local = torch.stack([rad * torch.cos(phi), rad * torch.sin(phi), torch.zeros(cnt, dtype=torch.float64)], 1)
            n_local = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(cnt, 3)
        elif kind == "lateral":
            phi = 2 * math.pi * uu[:, 0]
            n_local = torch.stack([torch.cos(phi), torch.sin(phi), torch.zeros(cnt, dtype=torch.float64)], 1)
            local = n_local * s[0]
            local[:, 2] = (2 * uu[:, 1] - 1) * s[2]
        else:  # sphere: z uniform in [-1, 1] gives uniform area (Archimedes)
            z = 2 * uu[:, 0] - 1
            phi = 2 * math.pi * uu[:, 1]
            rho = torch.sqrt((1 - z * z).clamp_min(0))
            n_local = torch.stack([rho * torch.cos(phi), rho * torch.sin(phi), z], 1)
            local = n_local * s[0]
        pts.append(local @ R.T + c)
        nrm.append(n_local @ R.T)
        pid.append(torch.full((cnt,), prim, dtype=torch.int64))
    return SurfaceSamples(torch.cat(pts), torch.cat(nrm), torch.cat(pid))
