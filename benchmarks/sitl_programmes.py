"""The step programmes ``benchmarks/sitl_record.py`` flies, one list of segments per setpoint form.

:data:`PROGRAMMES` (``--programme steps``): level steps, ramps and jumps; :data:`VERTICAL`
(``vertical``): climbs and descents alone and during horizontal legs; :data:`FAST_VERTICAL`
(``fast-vertical``): past ArduCopter's WPNAV speed limits. Positions are relative to where
each form begins; NED.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

MASK = {"pos_vel_accel": 0x0C00, "vel_accel": 0x0C07, "accel": 0x0C3F}
FORMS = tuple(MASK)
TAKEOFF_M = 8.0
Z3 = (0.0, 0.0, 0.0)

#: A setpoint relative to the segment's anchor (the measured position where the form began):
#: (form, pos, vel, acc) NED at time t into the segment.
Setpoint = tuple[str, tuple[float, float, float], tuple[float, float, float],
                 tuple[float, float, float]]


@dataclass(frozen=True)
class Segment:
    name: str
    duration_s: float
    at: Callable[[float], Setpoint]


def hold_pva(p: tuple[float, float, float]) -> Callable[[float], Setpoint]:
    return lambda t: ("pos_vel_accel", p, Z3, Z3)


def min_jerk(p0: tuple[float, ...], p1: tuple[float, ...], move_s: float
             ) -> Callable[[float], Setpoint]:
    """A smooth move p0 -> p1 over move_s (peak speed 1.875 D/T, peak accel 5.77 D/T^2),
    then a hold at p1."""
    d = np.subtract(p1, p0)

    def at(t: float) -> Setpoint:
        s = min(max(t / move_s, 0.0), 1.0)
        f = 10 * s**3 - 15 * s**4 + 6 * s**5
        fd = (30 * s**2 - 60 * s**3 + 30 * s**4) / move_s if t < move_s else 0.0
        fdd = (60 * s - 180 * s**2 + 120 * s**3) / move_s**2 if t < move_s else 0.0
        return ("pos_vel_accel", tuple(p0 + f * d), tuple(fd * d), tuple(fdd * d))
    return at


def ramp(p0: tuple[float, ...], v: tuple[float, ...], ramp_s: float
         ) -> Callable[[float], Setpoint]:
    """Constant velocity v from p0 for ramp_s (a velocity step with a consistent position),
    then an abrupt stop at the end point."""
    def at(t: float) -> Setpoint:
        if t < ramp_s:
            return ("pos_vel_accel", tuple(np.add(p0, np.multiply(v, t))), tuple(v), Z3)
        return ("pos_vel_accel", tuple(np.add(p0, np.multiply(v, ramp_s))), Z3, Z3)
    return at


def vel(v: tuple[float, float, float], a: tuple[float, float, float] = Z3
        ) -> Callable[[float], Setpoint]:
    return lambda t: ("vel_accel", Z3, v, a)


def vel_ramp(v0: tuple[float, ...], acc: tuple[float, ...], ramp_s: float
             ) -> Callable[[float], Setpoint]:
    """Velocity v0 + acc*t with acc as feed-forward for ramp_s, then the end velocity."""
    def at(t: float) -> Setpoint:
        if t < ramp_s:
            return ("vel_accel", Z3, tuple(np.add(v0, np.multiply(acc, t))), tuple(acc))
        return ("vel_accel", Z3, tuple(np.add(v0, np.multiply(acc, ramp_s))), Z3)
    return at


def accel(a: tuple[float, float, float]) -> Callable[[float], Setpoint]:
    return lambda t: ("accel", Z3, Z3, a)


def pulse(name: str, axis: int, a_mps2: float, half_s: float, stop_s: float) -> list[Segment]:
    """+a for half_s then -a for half_s (the vehicle comes back to rest), then a
    velocity-zero hold: the station's acceleration-only form and how a flight ends it."""
    up = [0.0, 0.0, 0.0]
    up[axis] = a_mps2
    down = [0.0, 0.0, 0.0]
    down[axis] = -a_mps2
    return [Segment(f"{name}_push", half_s, accel(tuple(up))),       # type: ignore[arg-type]
            Segment(f"{name}_brake", half_s, accel(tuple(down))),    # type: ignore[arg-type]
            Segment(f"{name}_stop", stop_s, vel(Z3))]


PROGRAMMES: dict[str, list[Segment]] = {
    "pos_vel_accel": [
        Segment("pva_settle", 4.0, hold_pva(Z3)),
        Segment("pva_mjN+4", 8.0, min_jerk(Z3, (4, 0, 0), 4.0)),
        Segment("pva_mjN-4", 8.0, min_jerk((4, 0, 0), Z3, 4.0)),
        Segment("pva_mjE+3", 8.0, min_jerk(Z3, (0, 3, 0), 3.0)),
        Segment("pva_rampW1.5", 9.0, ramp((0, 3, 0), (0, -1.5, 0), 4.0)),
        Segment("pva_jumpN+2", 6.0, hold_pva((2, -3, 0))),
        Segment("pva_jumpHome", 7.0, hold_pva(Z3)),
    ],
    "vel_accel": [
        Segment("va_settle", 3.0, vel(Z3)),
        Segment("va_vN+1", 4.0, vel((1, 0, 0))),
        Segment("va_vN+1_stop", 4.0, vel(Z3)),
        Segment("va_vN-2", 4.0, vel((-2, 0, 0))),
        Segment("va_vN-2_stop", 4.0, vel(Z3)),
        Segment("va_vE+3", 3.0, vel((0, 3, 0))),
        Segment("va_vE+3_stop", 5.0, vel(Z3)),
        Segment("va_rampE-", 4.0, vel_ramp(Z3, (0, -1, 0), 3.0)),
        Segment("va_rampE+", 3.0, vel_ramp((0, -3, 0), (0, 1, 0), 3.0)),
        Segment("va_ramp_stop", 4.0, vel(Z3)),
        Segment("va_vN+2", 2.0, vel((2, 0, 0))),
        Segment("va_vN+2_stop", 4.0, vel(Z3)),
    ],
    "accel": [
        Segment("acc_settle", 3.0, vel(Z3)),
        *pulse("acc_N1", 0, 1.0, 2.0, 4.0),
        *pulse("acc_E-2", 1, -2.0, 1.0, 4.0),
        *pulse("acc_N-1.5", 0, -1.5, 1.5, 4.0),
        *pulse("acc_E1", 1, 1.0, 2.0, 4.0),
    ],
}


def pulse3(name: str, a: tuple[float, float, float], half_s: float, stop_s: float
           ) -> list[Segment]:
    """:func:`pulse` along any direction (a climb or descent, alone or with a horizontal
    component)."""
    down = (-a[0], -a[1], -a[2])
    return [Segment(f"{name}_push", half_s, accel(a)),
            Segment(f"{name}_brake", half_s, accel(down)),
            Segment(f"{name}_stop", stop_s, vel(Z3))]


#: Vertical motion (NED: -z is up), from the take-off height (8 m): climbs and descents alone
#: and during horizontal legs, in each form; the vehicle never goes below its start height
#: in the position form and ends every form within a few metres of where it began.
VERTICAL: dict[str, list[Segment]] = {
    "pos_vel_accel": [
        Segment("vpva_settle", 3.0, hold_pva(Z3)),
        Segment("vpva_mjUp3", 7.0, min_jerk(Z3, (0, 0, -3), 3.0)),
        Segment("vpva_mjDown3", 7.0, min_jerk((0, 0, -3), Z3, 3.0)),
        Segment("vpva_mjN+4Up3", 8.0, min_jerk(Z3, (4, 0, -3), 4.0)),
        Segment("vpva_mjSEDown3", 8.0, min_jerk((4, 0, -3), (0, 3, 0), 4.0)),
        Segment("vpva_rampWUp", 6.0, ramp((0, 3, 0), (0, -1.5, -1.0), 2.0)),
        Segment("vpva_jumpDown2", 6.0, hold_pva((0, 0, 0))),
        Segment("vpva_jumpUp2.5", 7.0, hold_pva((0, 0, -2.5))),
        Segment("vpva_jumpHomeN2", 7.0, hold_pva((2, 0, 0))),
    ],
    "vel_accel": [
        Segment("vva_settle", 3.0, vel(Z3)),
        Segment("vva_vUp1", 3.0, vel((0, 0, -1))),
        Segment("vva_vUp1_stop", 4.0, vel(Z3)),
        Segment("vva_vDown1", 3.0, vel((0, 0, 1))),
        Segment("vva_vDown1_stop", 4.0, vel(Z3)),
        Segment("vva_vN+2Up1", 3.0, vel((2, 0, -1))),
        Segment("vva_vN+2Up1_stop", 4.0, vel(Z3)),
        Segment("vva_vE-2Down1", 3.0, vel((0, -2, 1))),
        Segment("vva_vE-2Down1_stop", 4.0, vel(Z3)),
        Segment("vva_rampUp", 2.0, vel_ramp(Z3, (0, 0, -1), 1.5)),
        Segment("vva_rampUp_back", 2.0, vel_ramp((0, 0, -1.5), (0, 0, 1), 1.5)),
        Segment("vva_rampUp_stop", 4.0, vel(Z3)),
        Segment("vva_vUp2", 2.0, vel((0, 0, -2))),
        Segment("vva_vUp2_stop", 4.0, vel(Z3)),
        Segment("vva_vDown1.5W1", 3.0, vel((0, 1, 1.5))),
        Segment("vva_vDown1.5W1_stop", 4.0, vel(Z3)),
    ],
    "accel": [
        Segment("vacc_settle", 3.0, vel(Z3)),
        *pulse3("vacc_Up1", (0, 0, -1.0), 1.5, 4.0),
        *pulse3("vacc_Down1", (0, 0, 1.0), 1.5, 4.0),
        *pulse3("vacc_N1.5Up1", (1.5, 0, -1.0), 1.5, 4.0),
        *pulse3("vacc_E-1.5Down1", (0, -1.5, 1.0), 1.5, 4.0),
    ],
}

#: Climbs and descents faster than ArduCopter's WPNAV_SPEED_UP/DN (2.5 / 1.5 m/s): does the
#: feed-forward take the vehicle past them (it does at 1.9 m/s, VERTICAL)?
FAST_VERTICAL: dict[str, list[Segment]] = {
    "pos_vel_accel": [
        Segment("fpva_settle", 3.0, hold_pva(Z3)),
        Segment("fpva_rampUp3", 6.0, ramp(Z3, (0, 0, -3.0), 2.0)),
        Segment("fpva_rampDown2.5", 6.0, ramp((0, 0, -6.0), (0, 0, 2.5), 2.0)),
        Segment("fpva_mjDown3N3", 7.0, min_jerk((0, 0, -1.0), (3, 0, 2.0), 1.6)),
    ],
    "vel_accel": [
        Segment("fva_settle", 2.0, vel(Z3)),
        Segment("fva_vUp3", 2.0, vel((0, 0, -3.0))),
        Segment("fva_vUp3_stop", 4.0, vel(Z3)),
        Segment("fva_vDown2.5", 2.0, vel((0, 0, 2.5))),
        Segment("fva_vDown2.5_stop", 4.0, vel(Z3)),
    ],
}

PROGRAMME_SETS = {"steps": PROGRAMMES, "vertical": VERTICAL, "fast-vertical": FAST_VERTICAL}


def programme(forms: list[str], programmes: dict[str, list[Segment]] = PROGRAMMES
              ) -> list[tuple[str, Segment]]:
    """(form, segment) in flight order."""
    return [(f, s) for f in forms for s in programmes[f]]
