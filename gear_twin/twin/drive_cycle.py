"""
Test drive cycle for the twin: a pure generator (no ROS; ``gear_twin_drive`` publishes it).

:func:`drive_cycle` returns sampled input-shaft torque (N m) and speed (rad/s) of a cycle in four
phases (fractions of the duration): run-up from standstill to rated speed and torque, a hold at
rated power with torque ripple at a shaft order, a load step, and a slow linear speed sweep at
rated torque (through the mesh resonance when the rating allows the speed). The demo reuses it.

``gear_twin_drive`` (:mod:`gear_twin.cli.drive` over :mod:`gear_twin.ros.drive`) publishes it in
real time on the twin's input topics.
"""

from dataclasses import dataclass
import math

from gear_twin.model.errors import ConfigError
import numpy as np


@dataclass(frozen=True)
class CyclePhases:
    """Fractions of the cycle duration and the shape of each phase (SI, fractions)."""

    run_up: float = 0.2            # fraction: standstill -> rated speed and torque
    hold: float = 0.25             # fraction: rated power with torque ripple
    step: float = 0.15             # fraction: torque stepped to step_factor x rated
    # the rest: speed sweep at rated torque
    ripple: float = 0.05           # torque ripple amplitude / rated torque
    ripple_order: float = 2.0      # ripple frequency in multiples of the shaft speed
    step_factor: float = 1.5       # torque during the load step / rated torque
    sweep_start: float = 0.25      # sweep start speed / rated speed
    sweep_end: float = 0.0         # sweep end speed / rated speed; 0: 0.9 x max_speed_factor

    def __post_init__(self):
        for name in ('run_up', 'hold', 'step'):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f'drive cycle {name} = {v!r}: allowed range [0, 1]')
        if self.run_up + self.hold + self.step > 1.0 + 1e-12:
            raise ConfigError('drive cycle: run_up + hold + step must not exceed 1')
        if not 0.0 <= self.ripple < 1.0:
            raise ConfigError(f'drive cycle ripple = {self.ripple!r}: allowed range [0, 1)')
        if not self.sweep_start > 0.0 or self.sweep_end < 0.0:
            raise ConfigError('drive cycle: sweep_start must be > 0 and sweep_end >= 0')


def drive_cycle(gearset, duration, rate, phases=CyclePhases(), t0=0.0):
    """
    Sample the drive cycle: return (t (s), torque (N m), speed (rad/s)) arrays.

    gearset: GearSet (its rating sets rated torque, speed and the speed limit); duration (s);
    rate: samples per second (Hz); t0: time of the first sample (s). The speed integral gives
    the shaft angle for the ripple, so the ripple follows the shaft order at any speed.
    Torque and speed stay within the rating's input limits (|T| <= max_torque_factor x rated,
    speed in (0, max_speed_factor x rated]).
    """
    if not (duration > 0.0 and math.isfinite(duration)):
        raise ConfigError(f'drive cycle duration = {duration!r}: must be > 0 s')
    if not (rate > 0.0 and math.isfinite(rate)):
        raise ConfigError(f'drive cycle rate = {rate!r}: must be > 0 Hz')
    r = gearset.rating
    w_rated, t_rated = r.speed, r.torque
    n = max(2, int(round(duration * rate)) + 1)
    t = np.arange(n) / rate
    u = t / duration
    a, b, c = phases.run_up, phases.run_up + phases.hold, \
        phases.run_up + phases.hold + phases.step
    end = phases.sweep_end if phases.sweep_end > 0.0 else 0.9 * r.max_speed_factor
    w_start = phases.sweep_start * w_rated
    speed = np.empty(n)
    torque = np.empty(n)
    # Run-up: smooth (half-cosine) ramp of speed and torque from standstill.
    up = u < a
    ramp = 0.5 - 0.5 * np.cos(np.pi * np.clip(u / a if a > 0 else 1.0, 0.0, 1.0))
    speed[up] = w_rated * ramp[up]
    torque[up] = t_rated * ramp[up]
    mid = (u >= a) & (u < c)
    speed[mid] = w_rated
    torque[mid] = t_rated
    torque[(u >= b) & (u < c)] = phases.step_factor * t_rated
    # Sweep: rated speed -> sweep start (half-cosine, 5 % of the sweep), then linear to the end.
    sw = u >= c
    if np.any(sw):
        span = max(1.0 - c, 1e-12)
        v = (u[sw] - c) / span
        settle = 0.05
        lo = w_rated + (w_start - w_rated) * (0.5 - 0.5 * np.cos(np.pi * np.clip(
            v / settle, 0.0, 1.0)))
        lin = w_start + (end * w_rated - w_start) * np.clip((v - settle) / (1 - settle), 0, 1)
        speed[sw] = np.where(v < settle, lo, lin)
        torque[sw] = t_rated
    # Ripple at ripple_order x shaft frequency during hold, step and sweep.
    angle = np.concatenate(([0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) / rate)))
    on = u >= a
    torque[on] += phases.ripple * t_rated * np.sin(phases.ripple_order * angle[on])
    limit = r.max_speed_factor * w_rated
    speed = np.clip(speed, 0.0, limit)
    torque = np.clip(torque, -r.max_torque_factor * t_rated, r.max_torque_factor * t_rated)
    return t + t0, torque, speed
