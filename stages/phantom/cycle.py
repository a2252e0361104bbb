"""The phantom's heart cycle: an ED-triggered beat of the ring, contracting, relaxing and refilling.

Frame 0 is end-diastole (ED), the reference geometry of ``physics.ring_mesh``. The cavity pressure
follows the Wiggers-like curve of ``phases.wiggers_pressure``: 1.3 kPa at ED (10 mmHg), a steep
isovolumic rise, 16 kPa at peak ejection (120 mmHg), 13 kPa at end-systole (ES), the isovolumic fall
to 0.5 kPa (4 mmHg) in early diastole, and the slow rise back to the ED pressure through filling. The muscle's
active tension (``stages.fem.active``: an active stress T_e c (x) c along the circumferential fibres)
follows a twitch s(t) (``twitch``) that makes the cavity behave as a heart's: its area constant
through isovolumic contraction (the first 50 ms, while the pressure rises to the aortic diastolic),
shrinking smoothly through ejection to ES (where s = 1), constant again through the 80 ms of
isovolumic relaxation while the pressure falls, then relaxing (s = cos^2, rapid filling) until the
tension has vanished (``phases.RELAXATION_S`` after ES), 0 through the rest of filling. Healthy tissue
contracts with amplitude ``tension_kpa`` (its tension at ES); the infarct (stiffer, ``PhantomGeometry.infarct_ratio``) with
``infarct_contractility`` times it (0: akinetic).

Small-strain device: the linear FEM core, linearised about the ED geometry, with the displacement
relative to ED, U(t) = (p(t) - p_ED) U_p + s(t) U_a, where U_p and U_a are the free body's responses
to a unit cavity pressure and to the unit active load (rigid motion removed as in ``physics``). The
wall's slowest elastic mode (about 280 rad/s) is far faster than the beat, so the motion is
quasi-static and the velocity is exact: V = p'(t) U_p + s'(t) U_a. The tension amplitude is chosen,
unless given, so that the healthy wall's endocardium moves inwards by ``endo_inward_mm`` (7 mm) at ES
(5-8 mm in health). Figures of the default ring (25/35 mm, E 75 kPa, nu 0.47), measured by
``cycle_figures``: healthy tension 55 kPa; remote wall: endocardial inward motion 7.1 mm, mid-wall
circumferential shortening 20 %, wall thickening 19 %; the akinetic infarct (ratio 3): pulled 1.6 mm
inwards by its neighbours while it thins by 11 % (dyskinetic thinning); the filling window (from
160 ms after ES) moves the healthy endocardium outwards by about 0.4 mm. Thickening stays below the
30-50 % of a real heart because a nearly incompressible wall in plane strain keeps its in-plane area:
the extra thickening that the long axis's shortening gives a real heart is outside a 2-D model.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from elastomap.stages.fem.active import active_tension_matrix
from elastomap.stages.fem.assembly import ElasticModel, pressure_load
from elastomap.stages.fem.mesh import Mesh, boundary_edges, edges_within
from elastomap.stages.fem.solvers import solve_static
from elastomap.stages.phantom.anatomy import CYCLE_DURATION_S, CYCLE_FRAMES
from elastomap.stages.phantom.physics import (
    DENSITY_KG_MM3,
    NORMAL_KPA,
    POISSON,
    PhantomGeometry,
    PhantomMotion,
    remove_rigid_motion,
    ring_mesh,
    support_dofs,
)
from elastomap.stages.phases import END_SYSTOLE_S, ISOVOLUMIC_RELAXATION_S, RELAXATION_S, wiggers_pressure

ENDO_INWARD_MM = 7.0
ISOVOLUMIC_CONTRACTION_S = 0.05  # 40-60 ms in health


def polygon_area(points: np.ndarray) -> np.ndarray:
    """Area (...,) of closed polygons (..., K, 2) (x, y), counter-clockwise positive (shoelace)."""
    x, y = points[..., 0], points[..., 1]
    return 0.5 * np.sum(x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y, axis=-1)


def twitch(times_s, es_s, pressure_rise_kpa, pressure_rate, endo, unit_pressure, unit_twitch, *,
           isovolumic_contraction_s, isovolumic_relaxation_s, relaxation_s):
    """The normalised active tension s (T,) and ds/dt (T,) 1/s of the beat (module docstring).

    From ED to the end of isovolumic relaxation s is what keeps the cavity on a physiological path
    given the pressure's outward push: its area constant for ``isovolumic_contraction_s``, shrinking
    (1 - cos) / 2 to its ES area until ES (s(ES) = 1), constant again through ``isovolumic_relaxation_s``
    while the pressure falls (the valves are closed: a non-contracting wall that recoils is matched by
    the rest); then s decays as cos^2 to 0 at ``relaxation_s`` after ES (rapid filling). The area is the
    endocardial polygon's, exactly: the nodes move affinely in s, so the area is quadratic in s.

    Parameters
    ----------
    pressure_rise_kpa, pressure_rate : (T,) p - p_ED (kPa) and its rate (kPa/s)
    endo : (K, 2) reference endocardial polygon (x, y) mm, counter-clockwise
    unit_pressure, unit_twitch : (K, 2) its nodes' displacement per kPa of pressure and at s = 1
    """
    t = np.asarray(times_s, dtype=np.float64)
    es = int(np.argmin(np.abs(t - es_s)))

    def area(s, rise):
        return polygon_area(endo + rise * unit_pressure + s * unit_twitch)

    ed_area, es_area = area(0.0, 0.0), area(1.0, pressure_rise_kpa[es])
    ejection = es_s - isovolumic_contraction_s
    phase = np.clip((t - isovolumic_contraction_s) / ejection, 0.0, 1.0)
    target = ed_area + (es_area - ed_area) * 0.5 * (1 - np.cos(np.pi * phase))
    moving = (t > isovolumic_contraction_s) & (t < es_s)
    target_rate = np.where(moving, (es_area - ed_area) * 0.5 * np.pi / ejection * np.sin(np.pi * phase), 0.0)
    s, ds = np.zeros_like(t), np.zeros_like(t)
    for k, rise in enumerate(pressure_rise_kpa):
        # area(s) = a2 s^2 + a1 s + a0 at this pressure: the root next to the linear one.
        a0, a_plus, a_minus = area(0.0, rise), area(1.0, rise), area(-1.0, rise)
        a2, a1 = 0.5 * (a_plus + a_minus) - a0, 0.5 * (a_plus - a_minus)
        linear = (target[k] - a0) / a1
        if abs(a2) > 1e-12:
            root = np.sqrt(max(a1**2 - 4 * a2 * (a0 - target[k]), 0.0))
            candidates = np.array([(-a1 + root) / (2 * a2), (-a1 - root) / (2 * a2)])
            s[k] = candidates[np.argmin(np.abs(candidates - linear))]
        else:
            s[k] = linear
        by_pressure = 0.5 * (area(s[k], rise + 1e-3) - area(s[k], rise - 1e-3)) / 1e-3  # exact: area is quadratic
        ds[k] = (target_rate[k] - by_pressure * pressure_rate[k]) / (2 * a2 * s[k] + a1)
    opening = es_s + isovolumic_relaxation_s
    held = float(np.interp(opening, t, s)) if np.any(t >= opening) else float(s[-1])  # s at mitral opening
    decay = relaxation_s - isovolumic_relaxation_s
    after = t > opening
    x = np.clip((t[after] - opening) / decay, 0.0, 1.0)
    s[after] = held * np.cos(0.5 * np.pi * x) ** 2
    ds[after] = np.where(x < 1, -held * np.sin(np.pi * x) * 0.5 * np.pi / decay, 0.0)
    return s, ds


@dataclass(frozen=True)
class CycleMotion:
    """The beat: ``motion`` (PhantomMotion: U, V relative to ED, pressure (T,) kPa), the active tension
    per element (Ne,) kPa at s = 1, the twitch s (T,), and the frames of ED and ES."""

    motion: PhantomMotion
    tension_kpa: np.ndarray
    twitch: np.ndarray
    ed: int
    es: int


def _free_response(K, supports, mesh: Mesh, node_mass: np.ndarray, load: np.ndarray) -> np.ndarray:
    """Displacement (2N,) of the free ring under a self-equilibrated load, rigid motion removed."""
    u = solve_static(K, load, supports, 0.0)
    return remove_rigid_motion(mesh.nodes, node_mass, u[None])[0]


def simulate_cycle(geometry: PhantomGeometry, *, frames: int = CYCLE_FRAMES, duration_s: float = CYCLE_DURATION_S,
                   infarct_contractility: float = 0.0, tension_kpa: float | None = None,
                   endo_inward_mm: float = ENDO_INWARD_MM, n_circumferential: int = 96) -> CycleMotion:
    """One ED-triggered beat sampled at ``frames`` frames over ``duration_s`` (frame 0 at ED).

    ``tension_kpa``: the healthy wall's active tension at ES; by default the one that moves the healthy
    endocardium (more than 60 degrees from the infarct's edges) inwards by ``endo_inward_mm`` at ES (a
    given one keeps the twitch's shape and scales the contraction). ``n_circumferential``: the FEM
    mesh's elements around the ring (``physics.ring_mesh``).
    """
    if frames < 8:
        raise ValueError(f"a cycle needs at least 8 frames (systole, relaxation and filling), got {frames}")
    if not 0 <= infarct_contractility <= 1:
        raise ValueError(f"infarct contractility is a fraction of the healthy tension in [0, 1], got {infarct_contractility}")
    times = duration_s * np.arange(frames) / frames  # the next beat's ED would be frame ``frames``
    scale = duration_s / CYCLE_DURATION_S
    es = int(np.argmin(np.abs(times - END_SYSTOLE_S * scale)))
    es_s = times[es]  # ES on a frame: the twitch peaks there, whatever the frame rate
    mesh = ring_mesh(geometry, n_circumferential=n_circumferential)
    model = ElasticModel.build(mesh, nu=POISSON, density=DENSITY_KG_MM3)
    E = NORMAL_KPA * np.where(mesh.regions == 1, geometry.infarct_ratio, 1.0)
    K = model.stiffness(E)
    supports = support_dofs(mesh, np.asarray(geometry.center))
    node_mass = model.mass(lumped=True).diagonal()[0::2]
    endo = mesh.boundary["endo"]
    U_p = _free_response(K, supports, mesh, node_mass, pressure_load(mesh, edges_within(boundary_edges(mesh), endo), 1.0))
    pattern = np.where(mesh.regions == 1, infarct_contractility, 1.0)
    U_a = _free_response(K, supports, mesh, node_mass, active_tension_matrix(mesh, np.asarray(geometry.center)) @ pattern)
    p, dp = wiggers_pressure(times, duration_s)
    radial = _radial(mesh, geometry, endo)
    remote = _remote(geometry, mesh.nodes[endo])
    # The healthy endocardium's inward motion (mm) per kPa of pressure and of tension: the amplitude's criterion.
    remote_p, remote_a = -(radial @ U_p)[remote].mean(), -(radial @ U_a)[remote].mean()
    if not remote_a > 0:
        raise ValueError("the active tension does not move the healthy wall inwards: check the ring's geometry")
    default_tension = (endo_inward_mm - remote_p * (p[es] - p[0])) / remote_a
    nodal = lambda u: u.reshape(-1, 2)[endo]  # noqa: E731
    s, ds = twitch(times, es_s, p - p[0], dp, mesh.nodes[endo], nodal(U_p), default_tension * nodal(U_a),
                   isovolumic_contraction_s=ISOVOLUMIC_CONTRACTION_S * scale,
                   isovolumic_relaxation_s=ISOVOLUMIC_RELAXATION_S * scale, relaxation_s=RELAXATION_S * scale)
    tension_kpa = default_tension if tension_kpa is None else tension_kpa
    U = (p - p[0])[:, None] * U_p[None] + (tension_kpa * s)[:, None] * U_a[None]
    V = dp[:, None] * U_p[None] + (tension_kpa * ds)[:, None] * U_a[None]
    motion = PhantomMotion(mesh, E, times, p, U, V, supports)
    return CycleMotion(motion, tension_kpa * pattern, s, 0, es)


def _radial(mesh: Mesh, geometry: PhantomGeometry, ids: np.ndarray):
    """(K, 2N) sparse-free dense map from nodal displacement to the outward radial displacement of nodes ``ids``."""
    d = mesh.nodes[ids] - np.asarray(geometry.center)
    d /= np.hypot(d[:, 0], d[:, 1])[:, None]
    out = np.zeros((len(ids), mesh.n_dofs))
    out[np.arange(len(ids)), 2 * ids] = d[:, 0]
    out[np.arange(len(ids)), 2 * ids + 1] = d[:, 1]
    return out


def _remote(geometry: PhantomGeometry, points: np.ndarray) -> np.ndarray:
    """Points more than 60 degrees from the infarct's edges (the remote, healthy wall)."""
    angle = np.arctan2(points[:, 1] - geometry.center[1], points[:, 0] - geometry.center[0])
    delta = np.abs(np.angle(np.exp(1j * (angle - np.deg2rad(geometry.infarct_center_deg)))))
    return delta > np.deg2rad(geometry.infarct_width_deg / 2 + 60.0)


def cycle_figures(cycle: CycleMotion, geometry: PhantomGeometry) -> dict:
    """The beat's physiological figures at ES, healthy (remote) wall and infarct: endocardial inward
    motion (mm), mid-wall circumferential shortening and wall thickening (fractions)."""
    mesh, U = cycle.motion.mesh, cycle.motion.U[cycle.es]
    endo, epi = mesh.boundary["endo"], mesh.boundary["epi"]
    endo_in = -_radial(mesh, geometry, endo) @ U
    epi_in = -_radial(mesh, geometry, epi) @ U
    endo_angle = np.arctan2(*(mesh.nodes[endo] - geometry.center)[:, ::-1].T)
    epi_angle = np.arctan2(*(mesh.nodes[epi] - geometry.center)[:, ::-1].T)
    # The epicardial inward motion at the endocardial nodes' angles (both sets are ordered by angle).
    order = np.argsort(epi_angle)
    epi_at_endo = np.interp(endo_angle, epi_angle[order], epi_in[order], period=2 * np.pi)
    r_endo = np.hypot(*(mesh.nodes[endo] - geometry.center).T)
    r_epi_at_endo = np.interp(endo_angle, epi_angle[order], np.hypot(*(mesh.nodes[epi] - geometry.center).T)[order],
                              period=2 * np.pi)
    thickness = r_epi_at_endo - r_endo
    thickening = (endo_in - epi_at_endo) / thickness
    mid_shortening = 0.5 * (endo_in + epi_at_endo) / (0.5 * (r_endo + r_epi_at_endo))
    remote = _remote(geometry, mesh.nodes[endo])
    infarct = geometry.in_infarct(endo_angle)
    summary = {}
    for name, where in (("remote", remote), ("infarct", infarct)):
        summary[name] = {"endo_inward_mm": float(np.median(endo_in[where])),
                         "circumferential_shortening": float(np.median(mid_shortening[where])),
                         "thickening": float(np.median(thickening[where]))}
    return summary
