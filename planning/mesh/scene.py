"""Mesh scenes: :class:`MeshScene`, the :class:`planning.scene.Scene` of closed triangle meshes
(ray-cast ``r(theta, phi)``, exact margins, clearance)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from planning.kinematics import ArmSetup
from planning.mesh.kernels import _segmented_min, _unit, closest_on_triangles
from planning.mesh.raycast import _first_components, _Surface
from planning.mesh.validation import (
    PLAUSIBLE_CAVITY_EXTENT_MM,
    TYPICAL_CAVITY_EXTENT_MM,
    UNIT_NAMES,
    UNIT_SCALE_MM,
    FloatArray,
    MeshSceneError,
    SurfaceMesh,
    check_surface,
)
from planning.scene import (
    RayCastScene,
    Scene,
    direction,
)

_CHUNK = 4096  # rays per batch: bounds the candidate-pair arrays
_SHAFT_SAMPLES = 16  # samples of the in-organ part of a penetrating shaft
_GOLDEN_STEPS = 16  # golden-section refinements of the deepest sample


# --------------------------------------------------------------------------- the scene
@dataclass
class _Geometry:
    """Everything shared by a scene and its inflated copies."""

    surfaces: tuple[_Surface, ...]  # cavity first
    port_mm: FloatArray
    port_gap_mm: float  # how far the port lies outside the cavity mesh (0 if inside)
    port_tolerance_mm: float

    @property
    def cavity_skip_mm(self) -> float:
        """Entry crossings this close to the port are the shaft passing through the wall."""
        return self.port_tolerance_mm if self.port_gap_mm > 0.0 else 0.0


class MeshScene(RayCastScene):
    """A scene of closed triangle meshes; implements :class:`planning.scene.Scene`.

    ``surfaces``: exactly one ``kind="cavity"`` surface and any number of organs (see
    :class:`SurfaceMesh`), all mm in the patient frame. ``port_tolerance_mm``: how far the
    port may lie outside the cavity mesh (chord error of a wall through the port).
    ``containment_tolerance_mm``: an organ is rejected when more than half of its vertices
    lie farther than this outside the cavity (parts outside are harmless: no ray from the
    port reaches them; the paper's liver protrudes by 18 mm).
    Raises :class:`MeshSceneError` on invalid input. See the module docstring for what is
    exact and what is approximate.
    """

    def __init__(
        self,
        name: str,
        setup: ArmSetup,
        surfaces: Sequence[SurfaceMesh],
        *,
        description: str = "",
        default_start_mm: Sequence[float] | None = None,
        default_goal_mm: Sequence[float] | None = None,
        units: str = "mm",
        port_tolerance_mm: float = 1.0,
        containment_tolerance_mm: float = 2.0,
    ) -> None:
        self.name = name
        self.setup = setup
        self.description = description
        self.margin_mm = 0.0
        self._geo = _build_geometry(
            surfaces, setup, units, port_tolerance_mm, containment_tolerance_mm
        )
        start, goal = default_start_mm, default_goal_mm
        if start is None or goal is None:
            auto_start, auto_goal = self._auto_endpoints()
            start = auto_start if start is None else start
            goal = auto_goal if goal is None else goal
        self.default_start_mm = tuple(float(x) for x in start)
        self.default_goal_mm = tuple(float(x) for x in goal)

    # ---------------------------------------------------------------- protocol
    @property
    def port_mm(self) -> FloatArray:
        """The trocar port ``p``, (3,), mm, patient frame."""
        return self._geo.port_mm

    @property
    def surface_names(self) -> tuple[str, ...]:
        """Surface names, cavity wall first, then organs."""
        return tuple(s.mesh.name for s in self._geo.surfaces)

    @property
    def surfaces(self) -> tuple[SurfaceMesh, ...]:
        """The validated surfaces (cavity first), mm."""
        return tuple(s.mesh for s in self._geo.surfaces)

    def _hits(
        self,
        directions: FloatArray,
        limit_mm: FloatArray | None = None,
        margin_mm: float | None = None,
    ) -> FloatArray:
        """``r`` per surface for unit rays (N, 3) (no hemisphere mask), (N, S), mm.

        With ``limit_mm`` (N,), pieces farther than the limit from the port are ignored, so
        values at or beyond the limit mean only "not before the limit". ``margin_mm``
        overrides the scene's margin (0 gives the plain meshes). Zero directions get 0.
        """
        d = np.atleast_2d(np.asarray(directions, dtype=np.float64))
        d, norm = _unit(d)
        n = d.shape[0]
        out = np.zeros((n, len(self._geo.surfaces)))
        m = self.margin_mm if margin_mm is None else margin_mm
        live = np.flatnonzero(norm > 0.0)
        if limit_mm is not None:  # similar depths share a chunk: short candidate prefixes
            live = live[np.argsort(limit_mm[live], kind="stable")]
        for lo in range(0, live.size, _CHUNK):
            idx = live[lo : lo + _CHUNK]
            lim = None if limit_mm is None else limit_mm[idx]
            out[idx] = self._hits_chunk(d[idx], lim, m)
        return out

    def _hits_chunk(self, d: FloatArray, limit_mm: FloatArray | None, m: float) -> FloatArray:
        n = d.shape[0]
        geo = self._geo
        out = np.empty((n, len(geo.surfaces)))
        cav = geo.surfaces[0]
        ray, t, exit_ = cav.crossings(d)  # never depth-limited: "no exit" means "outside"
        t_exit = _segmented_min(ray[exit_], t[exit_], n)
        far_entry = ~exit_ & (t > geo.cavity_skip_mm)
        t_entry = _segmented_min(ray[far_entry], t[far_entry], n)
        r0 = np.where(t_exit <= t_entry * (1.0 + 1e-12), t_exit, 0.0)
        r0 = np.where(np.isfinite(r0), r0, 0.0)
        if m > 0.0:
            a1, b1, a2 = _first_components(*cav.shell(m).intervals(d, limit_mm), n)
            skip = a1 <= geo.cavity_skip_mm
            r_cav = np.where(skip, np.where(b1 < r0, a2, 0.0), a1)
            out[:, 0] = np.minimum(r_cav, r0)
        else:
            out[:, 0] = r0
        for j, s in enumerate(geo.surfaces[1:], start=1):
            if m > 0.0:
                a1, _, _ = _first_components(*s.shell(m).intervals(d, limit_mm), n)
                out[:, j] = a1
            else:
                ray, t, exit_ = s.crossings(d, limit_mm)
                t_in = _segmented_min(ray[~exit_], t[~exit_], n)
                t_out = _segmented_min(ray[exit_], t[exit_], n)
                out[:, j] = np.where(t_out < t_in * (1.0 - 1e-12), 0.0, t_in)
        return out

    def is_free(self, tip_mm_patient: FloatArray, margin_mm: float = 0.0) -> NDArray[np.bool_]:
        """Star-shaped test for tip and shaft: below the port and depth < r - margin, (N,).

        Exact for the (inflated) meshes; ``margin_mm`` here is along the ray, as in the
        analytic scene (use :meth:`inflated` for a Euclidean margin).
        """
        x = np.atleast_2d(np.asarray(tip_mm_patient, dtype=np.float64))
        v = x - self.port_mm
        depth = np.linalg.norm(v, axis=1)
        free = np.zeros(x.shape[0], dtype=bool)
        live = (v[:, 2] < 0.0) & (depth > 0.0)
        idx = np.flatnonzero(live)
        if self.margin_mm > 0.0 and idx.size:
            # grown surfaces are hit no later than the meshes: test the cheap base first
            e = v[idx] / depth[idx, None]
            lim = depth[idx] + max(margin_mm, 0.0) + 1e-6
            r = np.min(self._hits(e, lim, margin_mm=0.0), axis=1)
            idx = idx[depth[idx] < r - margin_mm]
        if idx.size:
            e = v[idx] / depth[idx, None]
            lim = depth[idx] + max(margin_mm, 0.0) + 1e-6
            r = np.min(self._hits(e, lim), axis=1)
            free[idx] = depth[idx] < r - margin_mm
        return free

    def inflated(self, margin_mm: float) -> MeshScene:
        """The scene with organs grown and the cavity wall moved in by ``margin_mm`` (>= 0).

        Exact Minkowski offsets of the meshes (see the module docstring); the result shares
        the prepared geometry with this scene and adds its margin to this scene's.
        """
        if not (math.isfinite(margin_mm) and margin_mm >= 0.0):
            raise ValueError(f"margin_mm must be finite and >= 0, got {margin_mm}")
        out = MeshScene.__new__(MeshScene)
        out.name = self.name
        out.setup = self.setup
        out.description = self.description
        out._geo = self._geo
        out.margin_mm = self.margin_mm + float(margin_mm)
        out.default_start_mm = self.default_start_mm
        out.default_goal_mm = self.default_goal_mm
        return out

    def signed_distance_mm(self, surface: str, x_mm: FloatArray) -> FloatArray:
        """Distance from points (N, 3) to one surface (grown by the margin), free side > 0."""
        j = self.surface_names.index(surface)
        sd = self._geo.surfaces[j].signed_distance(np.atleast_2d(x_mm))
        free_side = -sd if j == 0 else sd
        return np.asarray(free_side - self.margin_mm)

    def tip_clearance_mm(self, x_mm: FloatArray) -> dict[str, FloatArray]:
        """Signed Euclidean distance from points (N, 3) to each surface, mm, keyed by name."""
        return {name: self.signed_distance_mm(name, x_mm) for name in self.surface_names}

    def shaft_clearance_mm(self, tip_mm_patient: FloatArray) -> dict[str, FloatArray]:
        """Minimum signed distance from each shaft segment (port -> tip) to each organ, mm.

        Returns ``{organ name: (N,)}``. Positive values are exact; where the shaft reaches
        into the organ the value is minus the penetration depth (:meth:`_penetration`).
        """
        tips = np.atleast_2d(np.asarray(tip_mm_patient, dtype=np.float64))
        n = tips.shape[0]
        v = tips - self.port_mm
        depth = np.linalg.norm(v, axis=1)
        e, _ = _unit(v)
        port = np.broadcast_to(self.port_mm, tips.shape)
        out: dict[str, FloatArray] = {}
        for s in self._geo.surfaces[1:]:
            ray, t, _ = s.crossings(e) if n else (np.zeros(0, np.int_), np.zeros(0), None)
            r_first = _segmented_min(ray, t, n)
            hit = (depth >= r_first) & (depth > 0.0)
            val = np.empty(n)
            clear = np.flatnonzero(~hit)
            val[clear] = s.segment_distance(port[clear], tips[clear])
            deep = np.flatnonzero(hit)
            if deep.size:
                val[deep] = self._penetration(s, e[deep], r_first[deep], depth[deep])
            out[s.mesh.name] = val - self.margin_mm
        return out

    def _penetration(
        self, s: _Surface, e: FloatArray, t_in: FloatArray, t_tip: FloatArray
    ) -> FloatArray:
        """Most negative signed distance on rays ``e`` (K, 3) over ``[t_in, t_tip]``, (K,).

        ``_SHAFT_SAMPLES`` samples, then golden-section search around the deepest one
        (exact when the depth is unimodal there, as in convex organs).
        """
        k = e.shape[0]

        def depth_at(t: FloatArray) -> FloatArray:  # (K, M) -> signed distance (K, M)
            pts = self.port_mm + t[..., None] * e[:, None, :]
            return s.signed_distance(pts.reshape(-1, 3)).reshape(t.shape)

        w = np.linspace(0.0, 1.0, _SHAFT_SAMPLES)
        ts = t_in[:, None] + w * (t_tip - t_in)[:, None]
        sd = depth_at(ts)
        j = np.argmin(sd, axis=1)
        rows = np.arange(k)
        best = sd[rows, j]
        lo = ts[rows, np.maximum(j - 1, 0)]
        hi = ts[rows, np.minimum(j + 1, _SHAFT_SAMPLES - 1)]
        ratio = (math.sqrt(5.0) - 1.0) / 2.0
        for _ in range(_GOLDEN_STEPS):
            ta, tb = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
            d = depth_at(np.column_stack([ta, tb]))
            a_lower = d[:, 0] < d[:, 1]
            best = np.minimum(best, d.min(axis=1))
            hi, lo = np.where(a_lower, tb, hi), np.where(a_lower, lo, ta)
        return np.asarray(np.minimum(best, 0.0))

    def clearance_mm(self, tip_mm_patient: FloatArray) -> dict[str, FloatArray]:
        """Euclidean clearance per surface for tips (N, 3), signed, mm, per sample.

        Organs: the minimum over the whole shaft segment including the tip. Cavity wall:
        the tip's distance (the shaft meets the wall at the port by construction).
        """
        tips = np.atleast_2d(np.asarray(tip_mm_patient, dtype=np.float64))
        cav = self.surface_names[0]
        out = {cav: self.signed_distance_mm(cav, tips)}
        out.update(self.shaft_clearance_mm(tips))
        return out

    def min_clearance_mm(self, tip_mm_patient: FloatArray) -> dict[str, tuple[float, int]]:
        """Minimum of :meth:`clearance_mm` over the samples, and where, per surface."""
        out: dict[str, tuple[float, int]] = {}
        for name, d in self.clearance_mm(tip_mm_patient).items():
            i = int(np.argmin(d))
            out[name] = (float(d[i]), i)
        return out

    def clearance_below_mm(
        self, tip_mm_patient: FloatArray, limit_mm: float
    ) -> tuple[str, float, int] | None:
        """``None`` if every sample keeps ``limit_mm`` from every surface; else the worst
        surface, its minimum clearance and where (from :meth:`min_clearance_mm`)."""
        name, (d, i) = min(self.min_clearance_mm(tip_mm_patient).items(), key=lambda kv: kv[1][0])
        return (name, d, i) if d < limit_mm else None

    def export(self) -> dict[str, object]:
        """Plain data (JSON-ready) with the full geometry, for independent checks."""
        surfaces: list[dict[str, object]] = []
        for s in self.surfaces:
            surfaces.append(
                {
                    "type": "triangle_mesh",
                    "name": s.name,
                    "kind": s.kind,
                    "forbidden": s.forbidden,
                    "source": s.source,
                    "n_vertices": int(s.vertices_mm.shape[0]),
                    "n_faces": int(s.faces.shape[0]),
                    "volume_mm3": s.volume_mm3,
                    "bounds_mm": [
                        [float(x) for x in s.vertices_mm.min(axis=0)],
                        [float(x) for x in s.vertices_mm.max(axis=0)],
                    ],
                    "vertices_mm": s.vertices_mm.tolist(),
                    "faces": s.faces.tolist(),
                }
            )
        return {
            "name": self.name,
            "description": self.description,
            "type": "mesh",
            "frame": "patient, mm, z up",
            "port_mm": [float(x) for x in self.port_mm],
            "base_mm": list(self.setup.base_mm_patient),
            "base_yaw_deg": self.setup.base_yaw_deg,
            "margin_mm": self.margin_mm,
            "surfaces": surfaces,
            "free_space": "inside the cavity surface, outside every organ surface, below the "
            "port (z < port z), and star-shaped from the port: a tip is free iff the segment "
            "port -> tip stays in that region (every surface grown by margin_mm, the cavity "
            "wall around the port excepted)",
            "default_start_mm": list(self.default_start_mm),
            "default_goal_mm": list(self.default_goal_mm),
        }

    # ---------------------------------------------------------------- helpers
    def _auto_endpoints(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Two free points at 60% of ``r`` on a cone 20 deg from vertical (phi = 0, pi)."""
        pts: list[tuple[float, ...]] = []
        for phi in (0.0, math.pi, 0.5 * math.pi, 1.5 * math.pi):
            e = direction(np.array([math.radians(160.0)]), np.array([phi]))
            r = float(self.radial_distance_mm(e)[0])
            if r > 0.0:
                pts.append(tuple(float(x) for x in self.port_mm + 0.6 * r * e[0]))
            if len(pts) == 2:
                break
        while len(pts) < 2:
            pts.append(tuple(float(x) for x in self.port_mm - np.array([0.0, 0.0, 1.0])))
        return pts[0], pts[1]


def _is_a_scene(s: MeshScene) -> Scene:  # mypy checks MeshScene against the protocol here
    return s


# --------------------------------------------------------------------------- validation
def _winding_number(mesh: SurfaceMesh, x: FloatArray) -> float:
    """Generalised winding number of a closed mesh at one point (Van Oosterom-Strackee)."""
    t = mesh.vertices_mm[mesh.faces] - x
    n = np.linalg.norm(t, axis=2)
    a, b, c = t[:, 0], t[:, 1], t[:, 2]
    num = np.einsum("ni,ni->n", a, np.cross(b, c))
    den = (
        n[:, 0] * n[:, 1] * n[:, 2]
        + np.einsum("ni,ni->n", a, b) * n[:, 2]
        + np.einsum("ni,ni->n", b, c) * n[:, 0]
        + np.einsum("ni,ni->n", c, a) * n[:, 1]
    )
    return float(np.sum(2.0 * np.arctan2(num, den)) / (4.0 * math.pi))


def _port_distance_mm(mesh: SurfaceMesh, x: FloatArray) -> float:
    """Unsigned distance from one point (3,) to a mesh, mm (exhaustive)."""
    tri = mesh.vertices_mm[mesh.faces]
    xx = np.broadcast_to(x, (tri.shape[0], 3))
    q, _ = closest_on_triangles(xx, tri[:, 0], tri[:, 1], tri[:, 2])
    return float(np.min(np.linalg.norm(q - xx, axis=1)))


def _units_hint(cavity: SurfaceMesh, units: str, port_mm: FloatArray | None = None) -> str:
    """``; looks like metres; set units = 'm'`` when another unit makes the cavity plausible."""
    scale = UNIT_SCALE_MM.get(units, 1.0)
    extent = float(np.ptp(cavity.vertices_mm, axis=0).max())
    lo, hi = TYPICAL_CAVITY_EXTENT_MM
    for u, s in UNIT_SCALE_MM.items():
        if u == units:
            continue
        f = s / scale
        if not lo <= extent * f <= hi:
            continue
        if port_mm is not None:
            scaled = SurfaceMesh(cavity.name, cavity.kind, cavity.vertices_mm * f, cavity.faces)
            if _winding_number(scaled, port_mm) < 0.5:
                continue
        return f"; looks like {UNIT_NAMES[u]}; set units = '{u}'"
    return ""


def _build_geometry(
    surfaces: Sequence[SurfaceMesh],
    setup: ArmSetup,
    units: str,
    port_tolerance_mm: float,
    containment_tolerance_mm: float,
) -> _Geometry:
    if not surfaces:
        raise MeshSceneError("a mesh scene needs a cavity surface; none given")
    names = [s.name for s in surfaces]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise MeshSceneError(f"surface names must be unique; repeated: {', '.join(dup)}")
    cavities = [s for s in surfaces if s.kind == "cavity"]
    if len(cavities) != 1:
        raise MeshSceneError(
            f"exactly one surface of kind 'cavity' is required, got {len(cavities)} "
            f"({', '.join(s.name for s in cavities) or 'none'})"
        )
    ordered = cavities + [s for s in surfaces if s.kind != "cavity"]
    checked = [check_surface(s) for s in ordered]
    cav = checked[0]
    port = np.asarray(setup.port_mm_patient, dtype=np.float64)
    extent = float(np.ptp(cav.vertices_mm, axis=0).max())
    lo, hi = PLAUSIBLE_CAVITY_EXTENT_MM
    if not lo <= extent <= hi:
        raise MeshSceneError(
            f"{cav.label}: cavity extent {extent:.4g} mm (units = '{units}') is implausible "
            f"for a body cavity (expected {TYPICAL_CAVITY_EXTENT_MM[0]:.0f}-"
            f"{TYPICAL_CAVITY_EXTENT_MM[1]:.0f} mm){_units_hint(cav, units)}"
        )
    prepared = [_Surface(s, port) for s in checked]
    sd_port = float(prepared[0].signed_distance(port[None])[0])  # > 0 outside the cavity
    if sd_port > port_tolerance_mm:
        raise MeshSceneError(
            f"{cav.label}: the port ({port[0]:.1f}, {port[1]:.1f}, {port[2]:.1f}) mm is "
            f"outside the cavity by {sd_port:.1f} mm (tolerance {port_tolerance_mm:g} mm); "
            "the port must be inside or on the cavity wall"
            f"{_units_hint(cav, units, port)}"
        )
    for s in prepared[1:]:
        if float(s.signed_distance(port[None])[0]) <= 0.0:
            raise MeshSceneError(f"{s.mesh.label}: the port lies inside this organ")
    geo = _Geometry(tuple(prepared), port, max(sd_port, 0.0), port_tolerance_mm)
    for s in prepared[1:]:
        vtx = s.mesh.vertices_mm
        vtx = vtx[:: max(1, vtx.shape[0] // 2000)]  # a spread-out sample bounds the cost
        sd = prepared[0].signed_distance(vtx)
        out = sd > containment_tolerance_mm
        if 2 * int(out.sum()) > vtx.shape[0]:
            raise MeshSceneError(
                f"{s.mesh.label}: the organ lies outside the cavity: {int(out.sum())} of "
                f"{vtx.shape[0]} sampled vertices are more than {containment_tolerance_mm:g} mm "
                f"outside (up to {float(sd.max()):.1f} mm); organs must be (mostly) inside "
                "the cavity"
            )
    return geo
