"""
The twin factory: the one place that builds a twin core, for the node, replay and the fleet.

``make_core`` builds the :class:`gear_twin.twin.twin.Twin` of a gear set (and modal basis);
``load_model`` reads the gear set and basis that a command line names. No ROS imports, so the
offline path (replay, fleet) builds its twin without the ROS layer.
"""


def make_core(gearset, basis=None, band=0.10):
    """Return the twin core: a gear_twin.twin.twin.Twin (imported here: it loads the kernels)."""
    from gear_twin.twin.twin import Twin
    return Twin(gearset, basis, band=band)


def load_model(config=None, basis_path=None):
    """Return (GearSet, ModalBasis or None) from --config / --basis, validated on load."""
    from gear_twin.model.params import load_gearset
    from gear_twin.model.resources import default_gearset_path
    gearset = load_gearset(config or default_gearset_path())
    basis = None
    if basis_path:
        from gear_twin.fe.basis import load_basis
        basis = load_basis(basis_path, gearset)
    return gearset, basis
