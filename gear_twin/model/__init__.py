"""
The physics of the gear stage, in SI units.

Parameters, geometry, tooth profile, mesh stiffness, loaded tooth contact, dynamics and their
reference solve, root and contact stress, ISO 6336, fatigue, resonance. No ROS, rerun, mcap or gmsh
imports (checked by the import contracts in .importlinter).
"""
