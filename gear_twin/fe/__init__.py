"""Finite-element model of the gear pair: meshing, assembly, solve, export, the modal basis."""

from gear_twin.fe.mesh import GearMesh, mesh_annulus, mesh_box, mesh_gear_pair, mesh_single_gear

__all__ = ['GearMesh', 'mesh_annulus', 'mesh_box', 'mesh_gear_pair', 'mesh_single_gear']
