"""The ``rect`` benchmark: the paper's synthetic experiment, made precise (SPEC section 6).

A 16 x 28 plane-strain block (nu = 0.49, density 1) with a hard disk (E = 105) and a soft
disk (E = 45) in normal tissue (E = 75); bottom fixed, top pushed down by
d(t) = -1.2 sin^2(pi t / 20) with the horizontal motion free, sides traction-free;
Rayleigh damping alpha = 0.05, beta = 0.005; 2 periods sampled every 0.2 (201 frames
including t = 0). Dimensionless units.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from elastomap.stages.fem.assembly import ElasticModel, rayleigh_damping
from elastomap.stages.fem.mesh import Mesh, rectangle_mesh
from elastomap.stages.fem.solvers import newmark_average_acceleration

WIDTH, HEIGHT = 16.0, 28.0
NU, DENSITY = 0.49, 1.0
ALPHA, BETA = 0.05, 0.005
AMPLITUDE, PERIOD = 1.2, 20.0
DT, N_FRAMES = 0.2, 200
REGIONS = ("normal", "hard", "soft")
REGION_MODULUS = {"normal": 75.0, "hard": 105.0, "soft": 45.0}
DISKS = {"hard": ((8.0, 20.0), 3.5), "soft": ((8.0, 8.0), 3.5)}
PAPER_CONDITIONS = [("none", None), ("gaussian", 20.0), ("gaussian", 30.0), ("poisson", 20.0), ("poisson", 30.0)]
# The paper's Table 1 per method: (normal, hard, soft) (mean, std) in kPa per condition of PAPER_CONDITIONS; None = FAILED.
PAPER_TABLE1 = {
    "ls": [((75.0, 0.0), (105.0, 0.0), (45.0, 0.0)), None, ((74.9, 2.9), (106.2, 9.1), (45.3, 3.2)), None, ((75.1, 3.6), (104.8, 7.9), (44.9, 2.8))],
    "ekf": [((74.9, 1.7), (105.2, 1.0), (46.0, 1.8)), ((76.0, 5.5), (101.8, 10.1), (46.0, 3.8)), ((76.6, 3.0), (104.2, 3.8), (47.1, 3.4)), ((77.1, 6.6), (100.6, 23.0), (50.1, 5.7)), ((75.0, 3.6), (103.8, 9.9), (47.9, 3.8))],
    "fsdi": [((75.0, 0.0), (105.0, 0.0), (45.0, 0.0)), None, ((74.8, 5.0), (106.4, 9.4), (45.4, 5.7)), None, ((75.1, 3.0), (104.7, 5.8), (44.9, 1.3))],
    "npfsi": [((74.8, 1.5), (104.1, 1.2), (46.3, 2.1)), ((73.3, 8.4), (100.9, 24.0), (47.0, 5.9)), ((73.8, 3.4), (102.6, 9.1), (44.9, 2.7)), ((74.8, 7.2), (100.1, 15.7), (45.2, 4.6)), ((73.9, 3.1), (102.3, 7.2), (44.8, 2.5))],
}


def rect_mesh(h: float = 2.0) -> Mesh:
    """The benchmark mesh with element regions 0 normal, 1 hard, 2 soft (by centroid)."""
    mesh = rectangle_mesh(WIDTH, HEIGHT, h)
    c = mesh.centroids()
    regions = np.zeros(mesh.n_elements, dtype=np.int64)
    for label, name in enumerate(REGIONS):
        if name in DISKS:
            (cx, cy), r = DISKS[name]
            regions[(c[:, 0] - cx) ** 2 + (c[:, 1] - cy) ** 2 <= r * r] = label
    return Mesh(mesh.nodes, mesh.elements, mesh.boundary, regions, REGIONS)


def true_modulus(mesh: Mesh) -> np.ndarray:
    """Young's modulus per element (Ne,) from the region labels."""
    return np.array([REGION_MODULUS[name] for name in REGIONS])[mesh.regions]


def top_displacement(t):
    """d(t), d'(t), d''(t) of the prescribed top-edge vertical displacement."""
    w = np.pi / PERIOD
    return (
        -AMPLITUDE * np.sin(w * t) ** 2,
        -AMPLITUDE * w * np.sin(2 * w * t),
        -2 * AMPLITUDE * w * w * np.cos(2 * w * t),
    )


def prescribed_dofs(mesh: Mesh) -> tuple[np.ndarray, np.ndarray]:
    """(dofs, top_mask): bottom u and v, top v; top_mask marks the top dofs."""
    bottom = np.sort(mesh.boundary["bottom"])
    top = np.sort(mesh.boundary["top"])
    dofs = np.concatenate([2 * bottom, 2 * bottom + 1, 2 * top + 1])
    top_mask = np.concatenate([np.zeros(2 * len(bottom), bool), np.ones(len(top), bool)])
    return dofs, top_mask


@dataclass(frozen=True)
class RectData:
    """Noise-free forward data of the benchmark.

    Attributes
    ----------
    model : ElasticModel
    E : ndarray (Ne,)
        True modulus.
    times : ndarray (T,)
    U, V : ndarray (T, n_dofs)
        Nodal displacement and velocity at the frames (the full state).
    prescribed : ndarray of int
        Prescribed dofs (their values in U, V are the exact boundary condition).
    """

    model: ElasticModel
    E: np.ndarray
    times: np.ndarray
    U: np.ndarray
    V: np.ndarray
    prescribed: np.ndarray


def simulate(h: float = 2.0, *, substeps: int = 10, n_frames: int = N_FRAMES, lumped_mass: bool = True) -> RectData:
    """Forward data by Newmark average acceleration, internal step dt / substeps.

    SPEC asks for an internal step of at most dt/10; the default is dt/10, the same
    integrator the identifiers' model uses between frames (their ``substeps`` = 10), so a
    noise-free run is a test of the implementation: any error left is a bug, not physics.
    (With data at dt/40 the time discretisations differ and noise-free LS stops at about
    9e-4 relative: the Newmark dispersion of the modes excited above the frame rate.)
    """
    if substeps < 10:
        raise ValueError("SPEC section 6 requires an internal step of at most dt/10")
    mesh = rect_mesh(h)
    model = ElasticModel.build(mesh, nu=NU, density=DENSITY)
    E = true_modulus(mesh)
    K = model.stiffness(E)
    M = model.mass(lumped=lumped_mass)
    C = rayleigh_damping(M, K, ALPHA, BETA)
    dofs, top_mask = prescribed_dofs(mesh)

    def motion(t):
        d, dd, ddd = top_displacement(t)
        return top_mask * d, top_mask * dd, top_mask * ddd

    times = DT * np.arange(n_frames + 1)
    traj = newmark_average_acceleration(
        M, C, K, times, substeps=substeps, prescribed=dofs, prescribed_motion=motion
    )
    return RectData(model, E, times, traj.U, traj.V, dofs)


def boundary_motion(mesh: Mesh):
    """(u_p, v_p) at any t of the prescribed dofs in sorted dof order (for the identifiers)."""
    dofs, top_mask = prescribed_dofs(mesh)
    top_sorted = top_mask[np.argsort(dofs)]

    def motion(t):
        d, dd, _ = top_displacement(t)
        return top_sorted * d, top_sorted * dd

    return motion


def noisy_measurements(data: RectData, noise: str, snr_db: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(U, V) with noise on the free dofs at the SNR (SPEC section 8); the prescribed dofs
    keep their exact boundary values (they are the benchmark's known boundary condition).
    The displacement noise is drawn first, then the velocity noise, from one generator."""
    from elastomap.stages.fem.solvers import free_dofs
    from elastomap.stages.noise import add_noise

    rng = np.random.default_rng(seed)
    free = free_dofs(data.model.n_dofs, data.prescribed)
    U, V = data.U.copy(), data.V.copy()
    U[:, free] = add_noise(data.U[:, free], snr_db, noise, rng)
    V[:, free] = add_noise(data.V[:, free], snr_db, noise, rng)
    return U, V


def identification_problem(data: RectData, U: np.ndarray, V: np.ndarray):
    """The IdentificationProblem of the benchmark for measured U, V."""
    from elastomap.stages.fem.solvers import free_dofs
    from elastomap.stages.identify.problem import IdentificationProblem

    return IdentificationProblem(
        data.model,
        data.times,
        U,
        V,
        free_dofs(data.model.n_dofs, data.prescribed),
        ALPHA,
        BETA,
        boundary_motion=boundary_motion(data.model.mesh),
    )


def region_scores(E: np.ndarray, mesh: Mesh) -> tuple[dict, bool]:
    """Per region mean, std, RMSE and truth of an estimate, and whether it FAILED.

    FAILED: any estimate not finite, or any region mean outside [0.5, 2] x its truth.
    """
    E = np.asarray(E, dtype=np.float64)
    failed = not np.all(np.isfinite(E))
    regions = {}
    for label, name in enumerate(REGIONS):
        values = E[mesh.regions == label]
        true = REGION_MODULUS[name]
        mean = float(np.mean(values))
        regions[name] = {
            "mean": mean,
            "std": float(np.std(values)),
            "rmse": float(np.sqrt(np.mean((values - true) ** 2))),
            "true": true,
        }
        failed |= not (0.5 * true <= mean <= 2.0 * true)
    return regions, bool(failed)


def paper_rmse(cell, truth=(75.0, 105.0, 45.0)):
    """Region RMSE sqrt(bias^2 + std^2) of a paper cell ((mean, std) per region), None if FAILED."""
    if cell is None:
        return None
    return [float((m - t) ** 2 + sd**2) ** 0.5 for (m, sd), t in zip(cell, truth)]
