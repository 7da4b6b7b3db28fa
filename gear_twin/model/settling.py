"""
How long the twin's start transient lasts: the ``settling`` stretch after every restart.

The twin (re)starts its dynamics in the quasi-static equilibrium of the first input sample
(:meth:`gear_twin.model.dynamics.DynamicsState.reset` with a torque), so a constant load at
constant stiffness has no transient at all. With a varying mesh stiffness, transmission error or
body modes the equilibrium is not yet the periodic steady state: the difference rings down like
the free response of the model. Every free solution of the mesh equation m_e x'' + c x' + k(t) x =
0 with a piecewise-constant k(t) decays as exp(-c t / (2 m_e)) (the real part of its roots in every
stiffness interval, whatever k is), and mode i as exp(-zeta_i omega_i t). The slowest of these
rates, sigma, gives the settling time

    t_settle = ln(1 / tolerance) / sigma,

after which the start transient is below ``tolerance`` times its initial size (the envelope;
:data:`SETTLING_TOLERANCE` by default). Contact loss (backlash) is not in this linear estimate. An
undamped model never settles: the time is capped at :data:`MAX_SETTLING_S`. No ROS imports.
"""

import math

import numpy as np

#: Start transient left at the end of the settling stretch, relative to its initial envelope.
SETTLING_TOLERANCE = 1e-3
#: Upper bound of the settling stretch (s), also for an undamped model.
MAX_SETTLING_S = 1.0


def decay_rate(model):
    """
    Return the slowest free-response decay rate sigma (1/s) of a MeshModel (0: undamped).

    The mesh: c / (2 m_e) (mesh_damping, equivalent_mass); each body mode: zeta_i 2 pi f_i.
    """
    rates = [float(model.mesh_damping) / (2.0 * float(model.equivalent_mass))]
    modal = getattr(model, 'modal', None)
    if modal is not None and len(modal.frequencies_hz):
        rates += list(2.0 * math.pi * np.asarray(modal.frequencies_hz, float)
                      * np.asarray(modal.damping_ratio, float))
    return max(0.0, min(rates))


def settling_time(model, tolerance=SETTLING_TOLERANCE, max_s=MAX_SETTLING_S):
    """Return the settling time (s) of a MeshModel for a relative tolerance in (0, 1)."""
    if not 0.0 < tolerance < 1.0:
        raise ValueError(f'settling tolerance = {tolerance!r}: allowed (0, 1)')
    sigma = decay_rate(model)
    if sigma <= 0.0:
        return float(max_s)
    return float(min(math.log(1.0 / tolerance) / sigma, max_s))


def settling_steps(core, tolerance=SETTLING_TOLERANCE):
    """Return the settling stretch in internal steps of a twin core (0 if it has no model)."""
    model = getattr(core, 'model', None)
    rate = getattr(core, 'rate', None)
    if model is None or rate is None:
        return 0
    return int(math.ceil(settling_time(model, tolerance) * float(rate) - 1e-9))


def restart_dynamics(core, torque, speed):
    """
    Restart a twin core's dynamics in the quasi-static equilibrium of (torque, speed).

    The time, mesh phase, fatigue damage and warnings are kept (a restart after a time reset or
    a long gap is not a reset of the gear's history). A core without a DynamicsState is reset
    with the torque if it takes one, else left alone. Return True when it restarted.
    """
    state = getattr(core, 'state', None)
    if state is not None and callable(getattr(state, 'reset', None)):
        state.reset(torque=float(torque), phase=float(state.mesh_phase), speed=float(speed),
                    time=float(state.time))
        return True
    try:
        core.reset(torque=float(torque))
    except TypeError:
        return False
    return True
