"""
gear_twin_view: write a rerun recording of a modal basis alone (mode shapes and frequencies).

    gear_twin_view cache/paper_gearset.npz --out modes.rrd [--config config/paper_gearset.yaml]

The recording holds both gear surfaces, every mode shape animated over the `mode_phase` timeline
(one view per mode, named with its frequency and gear) and the mode table as a markdown
document. With --config the gears are placed in mesh and the line of action is drawn; with
--connect the recording also streams to a running viewer (`rerun` on this or another machine).
"""


def write_basis_recording(basis, out=None, gearset=None, address=None, mode_frames=24,
                          mode_amplitude=0.08):
    """Write the basis-only recording to out (.rrd) and/or address; return the closed logger."""
    from gear_twin.viz.logger import RerunLogger
    logger = RerunLogger(basis=basis, path=out, address=address, gearset=gearset,
                         max_mesh_hz=0, layout='basis', mode_frames=mode_frames,
                         mode_amplitude=mode_amplitude)
    logger.close()
    return logger
