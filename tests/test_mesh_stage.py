"""The mesh stage on phantom wall masks: quality, fidelity to the contours, regions, export."""
from pathlib import Path

import imageio.v3 as iio
import meshio
import numpy as np
import pytest
from skimage.draw import disk

from elastomap.pipeline.export import write_vtu
from elastomap.stages.phantom.physics import PhantomGeometry, ring_mesh
from elastomap.stages.wall_mesh import (
    MeshSettings,
    contours_from_mask,
    distance_to_polygon,
    element_angles,
    label_regions,
    mesh_wall,
)

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "phantom_default"


def ring_mask(irregularity=0.0, size=112):
    """Rasterise the phantom ring (pixel centres inside the wall) independently of the renderer."""
    from matplotlib.path import Path as MplPath

    mesh = ring_mesh(PhantomGeometry(irregularity=irregularity))
    yy, xx = np.mgrid[:size, :size]
    pts = np.column_stack([xx.ravel(), yy.ravel()]).astype(float)
    inside_epi = MplPath(mesh.nodes[mesh.boundary["epi"]]).contains_points(pts)
    inside_endo = MplPath(mesh.nodes[mesh.boundary["endo"]]).contains_points(pts)
    return (inside_epi & ~inside_endo).reshape(size, size)


@pytest.mark.parametrize("irregularity", [0.0, 0.08])
@pytest.mark.parametrize("order", [1, 2])
def test_wall_mesh_meets_quality_area_and_boundary_targets(irregularity, order):
    mask = ring_mask(irregularity)
    contours = contours_from_mask(mask)
    mesh = mesh_wall(contours, MeshSettings(order=order))
    assert 300 <= mesh.n_elements <= 600
    assert element_angles(mesh).min() >= 20.0  # measured 32.8 degrees on the circular ring
    assert abs(mesh.areas().sum() / mask.sum() - 1) < 0.03
    for name, polygon in (("endo", contours.endo), ("epi", contours.epi)):
        assert distance_to_polygon(mesh.nodes[mesh.boundary[name]], polygon).max() < 0.5


def test_element_size_sets_the_element_count():
    contours = contours_from_mask(ring_mask())
    coarse = mesh_wall(contours, MeshSettings(element_size_mm=4.0))
    fine = mesh_wall(contours, MeshSettings(element_size_mm=2.0))
    assert 3.0 < fine.n_elements / coarse.n_elements < 5.5


@pytest.mark.skipif(not SAMPLE.exists(), reason="sample_data/phantom_default is not in this checkout")
def test_infarct_mask_labels_the_elements_inside_it():
    mask = iio.imread(SAMPLE / "myocardium_mask.png") > 0
    infarct = iio.imread(SAMPLE / "infarct_mask.png") > 0
    mesh = label_regions(mesh_wall(contours_from_mask(mask)), infarct)
    fraction = mesh.areas()[mesh.regions == 1].sum() / mesh.areas().sum()
    assert abs(fraction - infarct.sum() / mask.sum()) < 0.03
    assert mesh.region_names == ("remote", "infarct")


def test_mesh_exports_to_a_vtu_that_meshio_reads_back(tmp_path):
    mesh = mesh_wall(contours_from_mask(ring_mask()), MeshSettings(order=2))
    E = np.linspace(50, 150, mesh.n_elements)
    write_vtu(tmp_path / "mesh.vtu", mesh, {"youngs_modulus_kpa": E})
    back = meshio.read(tmp_path / "mesh.vtu")
    assert back.cells[0].type == "triangle6"
    np.testing.assert_array_equal(back.cells[0].data, mesh.elements)
    np.testing.assert_allclose(back.cell_data["youngs_modulus_kpa"][0], E)


def test_a_disk_is_not_a_ring():
    mask = np.zeros((64, 64), bool)
    mask[disk((32, 32), 20)] = True
    with pytest.raises(ValueError, match="ring"):
        contours_from_mask(mask)


def test_two_separate_rings_are_rejected():
    mask = np.zeros((64, 128), bool)
    for c in (32, 96):
        mask[disk((32, c), 20)] = True
        mask[disk((32, c), 12)] = False
    with pytest.raises(ValueError, match="pieces"):
        contours_from_mask(mask)


def test_an_element_size_that_leaves_too_few_elements_is_rejected():
    with pytest.raises(ValueError, match="dozen"):
        mesh_wall(contours_from_mask(ring_mask()), MeshSettings(element_size_mm=60.0))
