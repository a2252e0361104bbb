"""Nodal kinematics from dense fields: exact for linear fields, edge nodes included."""
import numpy as np
import pytest
from skimage.draw import disk

from elastomap.stages.sample import sample_kinematics
from elastomap.stages.wall_mesh import contours_from_mask, mesh_wall


def ring_wall(size=96):
    wall = np.zeros((size, size), bool)
    wall[disk((48, 48), 35)] = True
    wall[disk((48, 48), 22)] = False
    return wall


def test_linear_fields_are_sampled_exactly_at_every_node_including_the_contours():
    wall = ring_wall()
    mesh = mesh_wall(contours_from_mask(wall))
    yy, xx = np.mgrid[:96, :96].astype(float)
    T = 3
    disp = np.zeros((T, 2, 96, 96))
    vel = np.zeros_like(disp)
    for t in range(T):
        disp[t, 0] = 0.01 * t * (xx - 48) + 0.2
        disp[t, 1] = -0.02 * t * (yy - 48)
        vel[t, 0] = 0.01 * (xx - 48)
        vel[t, 1] = 0.03 * (xx - yy)
    disp[:, :, ~wall] = 0  # the tracker leaves zeros outside the wall
    vel[:, :, ~wall] = 0
    U, Udot = sample_kinematics(mesh.nodes, disp, vel, wall)
    x, y = mesh.nodes[:, 0], mesh.nodes[:, 1]
    # The field is continued linearly past the wall, so contour nodes are exact too (a
    # nearest-value fill erred by up to the field's change over a pixel, 0.03 here).
    for t in range(T):
        np.testing.assert_allclose(U[t, 0::2], 0.01 * t * (x - 48) + 0.2, atol=1e-4)
        np.testing.assert_allclose(U[t, 1::2], -0.02 * t * (y - 48), atol=1e-4)
    np.testing.assert_allclose(Udot[1, 1::2], 0.03 * (x - y), atol=1e-4)
    interior = np.setdiff1d(np.arange(mesh.n_nodes), np.concatenate([mesh.boundary["endo"], mesh.boundary["epi"]]))
    np.testing.assert_allclose(U[2, 0::2][interior], 0.02 * (x[interior] - 48) + 0.2, atol=1e-9)


def test_nodes_outside_the_tracked_wall_are_rejected():
    wall = ring_wall()
    fields = np.zeros((2, 2, 96, 96))
    with pytest.raises(ValueError, match="outside"):
        sample_kinematics(np.array([[2.0, 2.0]]), fields, fields, wall)
