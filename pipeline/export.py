"""Writers of stage results in formats other tools read (ParaView: VTU via meshio)."""
from __future__ import annotations

from pathlib import Path

import meshio
import numpy as np

from elastomap.stages.fem.mesh import Mesh


def write_vtu(path: str | Path, mesh: Mesh, cell_data: dict[str, np.ndarray] | None = None) -> None:
    """The mesh as an unstructured-grid VTU (points in mm, z = 0) with per-element data.

    6-node triangles are written as VTK quadratic triangles (meshio "triangle6", same node order).
    """
    points = np.column_stack([mesh.nodes, np.zeros(mesh.n_nodes)])
    kind = "triangle" if mesh.order == 1 else "triangle6"
    data = {"region": [mesh.regions.astype(np.int32)]}
    for name, values in (cell_data or {}).items():
        values = np.asarray(values)
        if values.shape[0] != mesh.n_elements:
            raise ValueError(f"cell data {name!r} has {values.shape[0]} values for {mesh.n_elements} elements")
        data[name] = [values]
    path = Path(path)
    tmp = path.with_name(path.stem + ".partial" + path.suffix)
    meshio.write(tmp, meshio.Mesh(points, [(kind, mesh.elements)], cell_data=data))
    tmp.replace(path)
