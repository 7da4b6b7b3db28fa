"""
gear_twin: a real-time digital twin of a spur-gear stage.

The numerical core (params, geometry, mesh stiffness, dynamics, FE, stress, fatigue) imports no ROS
package; the ROS 2 node, bag and rerun layers are thin wrappers over it.
"""

from gear_twin.model.geometry import pair_geometry, PairGeometry
from gear_twin.model.params import (ConfigError, Damping, Gear, GearSet, load_gearset, Material,
                                    ModelOptions, Rating, Web)

__all__ = ['ConfigError', 'Damping', 'Gear', 'GearSet', 'load_gearset', 'Material',
           'ModelOptions', 'pair_geometry', 'PairGeometry', 'Rating', 'Web']
__version__ = '0.1.0'
