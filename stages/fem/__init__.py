"""Finite element core: plane-strain linear elasticity on 3- and 6-node triangles.

Modules: ``mesh`` (the mesh type and builders), ``elements`` (shape functions and
quadrature), ``elasticity`` (constitutive law and element matrices), ``assembly``
(sparse global matrices, the G-matrix of the identification form, loads),
``solvers`` (static and Newmark dynamic solutions with prescribed displacements).
"""
from elastomap.stages.fem.assembly import ElasticModel
from elastomap.stages.fem.mesh import Mesh

__all__ = ["ElasticModel", "Mesh"]
