"""The phantom's mechanics: a left-ventricle ring filled passively under a cavity pressure.

A short-axis ring (reference endocardial radius 25 mm, epicardial 35 mm by default, optionally
mildly non-circular), normal myocardium E = 75 kPa with a transmural infarct sector of E = ratio x 75,
nu = 0.47, density 1.05e-6 kg/mm^3 (mm, s, kg: forces in mN, stresses in kPa). The cavity
pressure rises smoothly, p(t) = p_max (1 - cos(pi t / t_end)) / 2, and acts on the
endocardium. 6-node triangles on a fine mesh (independent of the mesh the pipeline builds
later), Newmark average acceleration with Rayleigh damping, and rigid-body motion removed
by a statically determinate support (three dofs on the epicardium: y at 0 and 180 degrees,
x at 90 degrees), which carries no reaction under the self-equilibrated pressure; the
displacement is then expressed in the wall's own frame (mass-weighted rigid translation and
rotation subtracted), so the support's arbitrary choice of frame does not show.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from elastomap.stages.fem.assembly import ElasticModel, pressure_load, rayleigh_damping
from elastomap.stages.fem.mesh import Mesh, annulus_mesh, boundary_edges, circle_projection, edges_within, to_quadratic
from elastomap.stages.fem.solvers import newmark_average_acceleration
from elastomap.stages.phantom.anatomy import ENDO_RADIUS_MM, EPI_RADIUS_MM  # noqa: F401  (re-exported)

NORMAL_KPA = 75.0
POISSON = 0.47
DENSITY_KG_MM3 = 1.05e-6


@dataclass(frozen=True)
class PhantomGeometry:
    """Where the ring and its infarct are.

    Attributes
    ----------
    center : (float, float)
        Ring centre (x, y) in mm.
    infarct_center_deg, infarct_width_deg : float
        Angular position (counter-clockwise from +x in the (x, y) frame; on screen, where y
        grows downward, that is clockwise) and width of the transmural infarct sector.
    infarct_ratio : float
        Infarct modulus over normal modulus (> 0).
    irregularity : float
        Relative amplitude of a smooth radial perturbation of both contours (0 = circular).
    endo_radius_mm, epi_radius_mm : float
        Reference radii of the ring (a hypertrophic wall: a small cavity and a thick wall).
    """

    center: tuple = (55.5, 55.5)
    infarct_center_deg: float = 45.0
    infarct_width_deg: float = 80.0
    infarct_ratio: float = 3.0
    irregularity: float = 0.0
    endo_radius_mm: float = ENDO_RADIUS_MM
    epi_radius_mm: float = EPI_RADIUS_MM

    def __post_init__(self):
        if not 0 < self.endo_radius_mm < self.epi_radius_mm:
            raise ValueError(f"ring radii must satisfy 0 < endocardial < epicardial, got {self.endo_radius_mm:g} "
                             f"and {self.epi_radius_mm:g} mm")
        if not self.infarct_ratio > 0:
            raise ValueError(f"infarct ratio must be > 0, got {self.infarct_ratio}")
        if not 0 < self.infarct_width_deg < 360:
            raise ValueError(f"infarct width must lie in (0, 360) degrees, got {self.infarct_width_deg}")
        if not 0 <= self.irregularity <= 0.15:
            raise ValueError(f"shape irregularity must lie in [0, 0.15] (a mild perturbation), got {self.irregularity}")

    def radius_scale(self, angle: np.ndarray) -> np.ndarray:
        """Relative radius of both contours at polar angle (rad); 1 for a circle."""
        e = self.irregularity
        return 1 + e * (0.6 * np.cos(2 * angle + 0.7) + 0.4 * np.sin(3 * angle - 0.3))

    def in_infarct(self, angle: np.ndarray) -> np.ndarray:
        delta = np.angle(np.exp(1j * (angle - np.deg2rad(self.infarct_center_deg))))
        return np.abs(delta) <= np.deg2rad(self.infarct_width_deg) / 2


def ring_mesh(geometry: PhantomGeometry, *, n_radial: int | None = None, n_circumferential: int = 96) -> Mesh:
    """6-node triangle mesh of the ring with regions 0 normal, 1 infarct and ordered sets;
    ``n_radial`` layers through the wall (default: 6 per 10 mm of wall, at least 6).

    Boundary sets ``endo`` and ``epi`` hold the boundary nodes (vertices and midsides) in
    counter-clockwise order around the ring.
    """
    radii = (geometry.endo_radius_mm, geometry.epi_radius_mm)
    if n_radial is None:
        n_radial = max(6, int(round(0.6 * (radii[1] - radii[0]))))
    base = annulus_mesh(*radii, n_radial, n_circumferential)
    quad = to_quadratic(base, project=circle_projection(radii))
    r = np.hypot(quad.nodes[:, 0], quad.nodes[:, 1])
    angle = np.arctan2(quad.nodes[:, 1], quad.nodes[:, 0])
    nodes = np.column_stack([np.cos(angle), np.sin(angle)]) * (r * geometry.radius_scale(angle))[:, None]
    nodes = nodes + np.asarray(geometry.center)
    centroid_angle = np.arctan2(*(quad.nodes[quad.elements[:, :3]].mean(axis=1)[:, ::-1].T))
    regions = geometry.in_infarct(centroid_angle).astype(np.int64)
    boundary = {}
    for name, ids in (("endo", quad.boundary["inner"]), ("epi", quad.boundary["outer"])):
        a = np.arctan2(quad.nodes[ids, 1], quad.nodes[ids, 0])
        boundary[name] = ids[np.argsort(a)]
    return Mesh(nodes, quad.elements, boundary, regions, ("normal", "infarct"))


def pressure_curve(times: np.ndarray, peak_kpa: float) -> np.ndarray:
    """p(t) = peak (1 - cos(pi t / t_end)) / 2: zero slope at both ends."""
    times = np.asarray(times, dtype=np.float64)
    return peak_kpa * 0.5 * (1 - np.cos(np.pi * (times - times[0]) / (times[-1] - times[0])))


@dataclass(frozen=True)
class PhantomMotion:
    """The FEM solution: nodal U, V (T, 2N) on ``mesh`` at ``times``; E per element (kPa)."""

    mesh: Mesh
    E: np.ndarray
    times: np.ndarray
    pressure_kpa: np.ndarray
    U: np.ndarray
    V: np.ndarray
    supports: np.ndarray


def simulate_filling(
    geometry: PhantomGeometry,
    *,
    frames: int = 20,
    frame_interval_s: float = 0.04,
    peak_pressure_kpa: float = 2.0,
    substeps: int = 20,
    damping_beta_s: float = 2e-3,
) -> PhantomMotion:
    """Passive filling of the ring, sampled at ``frames`` frames (frame 0 at rest, p = 0).

    The wall's breathing mode (about 280 rad/s at 75 kPa) is far faster than the filling,
    so the motion is quasi-static with a small inertial part; stiffness-proportional damping
    (beta, about 30 % of critical for that mode) keeps what the start excites from ringing.
    """
    if frames < 2:
        raise ValueError(f"frames must be >= 2, got {frames}")
    if frame_interval_s <= 0:
        raise ValueError(f"frame interval must be > 0 s, got {frame_interval_s}")
    mesh = ring_mesh(geometry)
    model = ElasticModel.build(mesh, nu=POISSON, density=DENSITY_KG_MM3)
    E = NORMAL_KPA * np.where(mesh.regions == 1, geometry.infarct_ratio, 1.0)
    K = model.stiffness(E)
    M = model.mass(lumped=False)
    C = rayleigh_damping(M, K, 0.0, damping_beta_s)
    endo_edges = edges_within(boundary_edges(mesh), mesh.boundary["endo"])
    unit_load = pressure_load(mesh, endo_edges, 1.0)
    times = frame_interval_s * np.arange(frames)
    supports = support_dofs(mesh, np.asarray(geometry.center))
    t_end = times[-1]

    def load(t):
        return unit_load * peak_pressure_kpa * 0.5 * (1 - np.cos(np.pi * t / t_end))

    traj = newmark_average_acceleration(M, C, K, times, substeps=substeps, load=load, prescribed=supports)
    node_mass = model.mass(lumped=True).diagonal()[0::2]
    U = remove_rigid_motion(mesh.nodes, node_mass, traj.U)
    V = remove_rigid_motion(mesh.nodes, node_mass, traj.V)
    return PhantomMotion(mesh, E, times, pressure_curve(times, peak_pressure_kpa), U, V, supports)


def remove_rigid_motion(nodes: np.ndarray, node_mass: np.ndarray, fields: np.ndarray) -> np.ndarray:
    """Subtract the mass-weighted rigid translation and (infinitesimal) rotation from nodal fields.

    The supports fix the rigid motion arbitrarily; the wall's own frame (no net translation or
    rotation of its mass) is the one a scanner sees after the heart's bulk motion.

    Parameters
    ----------
    nodes : (N, 2); node_mass : (N,); fields : (T, 2N) interleaved.
    """
    w = node_mass / node_mass.sum()
    X = nodes - w @ nodes
    u = fields.reshape(len(fields), -1, 2)
    t = np.einsum("n,tnd->td", w, u)
    r = u - t[:, None, :]
    omega = np.einsum("n,tn->t", w, X[:, 0] * r[..., 1] - X[:, 1] * r[..., 0]) / (w @ (X**2).sum(axis=1))
    rigid = t[:, None, :] + omega[:, None, None] * np.stack([-X[:, 1], X[:, 0]], axis=1)[None]
    return (u - rigid).reshape(fields.shape)


def support_dofs(mesh: Mesh, center: np.ndarray) -> np.ndarray:
    """Three epicardial dofs that remove rigid motion: y at 0 and 180 degrees, x at 90 degrees."""
    epi = mesh.boundary["epi"]
    angle = np.arctan2(mesh.nodes[epi, 1] - center[1], mesh.nodes[epi, 0] - center[0])

    def nearest(target):
        return epi[np.argmin(np.abs(np.angle(np.exp(1j * (angle - target)))))]

    return np.array([2 * nearest(0.0) + 1, 2 * nearest(np.pi) + 1, 2 * nearest(np.pi / 2)])
