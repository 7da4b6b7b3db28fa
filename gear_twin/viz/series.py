"""
Names shared by the rerun logger and its blueprint: timelines, the scalar series and the plots.

Every series is logged under its entity in the engineering unit of its name (`Series.display`);
`PLOTS` groups them into the blueprint's time-series views (see gear_twin.viz.logger).
"""

from dataclasses import dataclass
import math

import numpy as np

TIMELINE = 'stamp'
MODE_TIMELINE = 'mode_phase'
#: Mesh-phase bins of the colour-peak search over an update interval (see _candidates).
PEAK_PHASE_BINS = 32
#: Stamps beyond this (ns, ~1973) are taken as ROS wall-clock/epoch time when time_kind='auto'.
EPOCH_THRESHOLD_NS = 100_000_000 * 1_000_000_000


RPM = 30.0 / math.pi      # rad/s -> rpm


@dataclass(frozen=True)
class Series:
    """
    One scalar time series: block attribute, entity path, legend name, colour (RGB).

    The recording holds display values in the engineering unit named in `name` (kN, MPa, um,
    rpm): value = scale x (SI value), or log10 of that when log10 is set (non-positive values
    are not logged). The ROS topics and bags stay SI; only the recording is scaled.
    """

    field: str
    entity: str
    name: str
    color: tuple
    scale: float = 1.0
    log10: bool = False

    def display(self, si):
        """Return the display values (float64 array) of SI values."""
        value = np.asarray(si, dtype=np.float64) * self.scale
        if self.log10:
            with np.errstate(divide='ignore', invalid='ignore'):
                value = np.log10(value)
        return value

    def si(self, display):
        """Return the SI values of display values (the inverse of display)."""
        value = np.asarray(display, dtype=np.float64)
        return (10.0 ** value if self.log10 else value) / self.scale


SERIES = (
    Series('torque', 'series/input/torque', 'input torque T1 (N m)', (31, 119, 180)),
    Series('speed', 'series/input/speed', 'pinion speed n1 (rpm)', (44, 160, 44), RPM),
    Series('mesh_frequency', 'series/mesh/frequency', 'mesh frequency f_z (Hz)',
           (148, 103, 189)),
    Series('force_dynamic', 'series/force/dynamic', 'dynamic F_d (kN)', (214, 39, 40), 1e-3),
    Series('force_static', 'series/force/static', 'static F_s (kN)', (60, 60, 60), 1e-3),
    Series('dynamic_factor', 'series/dynamic_factor', 'K = F_d / F_s (-)', (255, 127, 14)),
    Series('deflection', 'series/mesh/deflection', 'mesh deflection x (µm)', (23, 190, 207),
           1e6),
    Series('contact', 'series/mesh/contact', 'contact (1, 0 open, -1)',
           (127, 127, 127)),
    Series('root_stress_pinion', 'series/stress/root_pinion', 'root pinion (MPa)',
           (31, 119, 180), 1e-6),
    Series('root_stress_wheel', 'series/stress/root_wheel', 'root wheel (MPa)',
           (44, 160, 44), 1e-6),
    Series('contact_stress', 'series/stress/contact', 'contact (MPa)', (214, 39, 40), 1e-6),
)
BLOCK_SERIES = (
    Series('damage_pinion', 'series/damage/pinion', 'log10 damage pinion (-)',
           (31, 119, 180), log10=True),
    Series('damage_wheel', 'series/damage/wheel', 'log10 damage wheel (-)', (44, 160, 44),
           log10=True),
    Series('life_remaining_pinion', 'series/life/pinion', 'log10 life pinion (h)',
           (31, 119, 180), 1.0 / 3600.0, log10=True),
    Series('life_remaining_wheel', 'series/life/wheel', 'log10 life wheel (h)',
           (44, 160, 44), 1.0 / 3600.0, log10=True),
)
SERIES_BY_ENTITY = {series.entity: series for series in SERIES + BLOCK_SERIES}
GEAR_NAMES = ('pinion', 'wheel')
_BLOCK_ENTITIES = frozenset(series.entity for series in BLOCK_SERIES)


@dataclass(frozen=True)
class PlotView:
    """
    A time-series view: title (with the unit), origin entity, legend entries and corner.

    legend = 0: no legend (one series, named by the title); n > 0: a legend of n entries in
    `corner`, over head room of LEGEND_HEADROOM x n of the data span above the data.
    """

    name: str
    origin: str
    legend: int = 0
    corner: str = 'LeftTop'


#: The twin layout's plots, top to bottom (a tuple: one row; rows of several share a line).
PLOTS = (
    (PlotView('Mesh force (kN)', 'series/force', 2),),
    (PlotView('Dynamic factor K (-)', 'series/dynamic_factor'),),
    (PlotView('Stress (MPa)', 'series/stress', 3),),
    (PlotView('Torque (N m)', 'series/input/torque'),
     PlotView('Speed (rpm)', 'series/input/speed'),
     PlotView('Mesh freq. (Hz)', 'series/mesh/frequency')),
    (PlotView('Deflection (µm)', 'series/mesh/deflection'),
     PlotView('Contact (1, 0 open, -1)', 'series/mesh/contact')),
    (PlotView('log10 damage (-)', 'series/damage', 2),       # rises: legend top left
     PlotView('log10 life (h)', 'series/life', 2, 'RightTop')),   # falls: top right
)
#: Head room above the data per legend entry (fraction of the data span): the legend sits there.
LEGEND_HEADROOM = 0.35
