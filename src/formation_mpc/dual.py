"""Forward-mode dual numbers for numba kernels: a value and its derivatives carried together.

A dual is a tuple ``(value, d_0, d_1, d_2, d_3)`` of five float64: the value of a quantity and its
partial derivatives with respect to the four negotiated parameters θ = (Ψ, γ, v_l, ω_l). Tuples are
passed by value and live in registers once numba inlines these helpers, so a rollout written in
dual arithmetic costs a small constant factor over the plain one, with exact derivatives of the
*discretized* computation (no truncation error, unlike finite differences).

Every per-robot formula of the package (leader arc, desired point, ε-point control, obstacle field,
unicycle step, costs) is written once in these operations. The plant simulation calls the same code
with constant duals (zero derivatives) and reads the value.
"""

from __future__ import annotations

import math
from typing import Any

from formation_mpc.jit import njit

#: Number of derivative slots: one per component of θ = (Ψ, γ, v_l, ω_l).
N_PARAMS = 4

#: LLVM fast-math flags of the compiled kernels that everything here is inlined into (the rollout, the plant
#: step, the controller): "contract" fuses a·b + c into one FMA, "arcp" turns x / y into x · (1/y) (one division
#: per dual quotient), "nsz" ignores the sign of zero (the only sign test here, copysign in `saturate_pair`, sees
#: |v| > v_max > 0), "afn" allows faster math functions. Not "nnan"/"ninf": non-finite values keep their meaning.
#: Not "reassoc": with it, the machine code a process compiles itself and the code it loads from numba's cache
#: group some sums differently, so the first run on a machine and every later run (or a node process and the
#: simulator beside it) differed in the last bit, which then grows over a closed-loop run; without it they are
#: bitwise equal (tests/test_determinism.py), at no measured cost (rollout gradient, N = 1,000, one thread:
#: 10.0 ms either way).
KERNEL_FASTMATH = {"contract", "arcp", "nsz", "afn"}

#: The decorator of every per-robot helper (here and in leader, unicycle, obstacles, follower, rollout): each is
#: compiled once per argument types and shared by all the kernels that call it (rollout, plant step, controller),
#: with the kernels' fast-math flags, and LLVM inlines it into every caller ("forceinline", the `alwaysinline`
#: attribute), so the machine code is that of one flat kernel. numba's own inline="always" would give the same
#: code but re-types the helper's whole call tree at every call site: the first run then compiled for 70 s of
#: CPU (paper-line) instead of about 15. Without the LLVM attribute the larger helpers stay calls, and the
#: rollout gradient takes 1.75x and the plant step 3x as long (derivative slots that are constant zero in the
#: caller are no longer folded away). Only compiled code calls the helpers, so they have no Python or C entry:
#: numba would build, optimize and compile one per helper, which took half of the helpers' compile time (6.1 of
#: paper-line's first-run 13.5 s of CPU went to the 33 helpers, 3.1 s without the entries). To call one from
#: Python, call it from an `njit` function of your own.
_NO_ENTRY: dict[str, Any] = {"no_cpython_wrapper": True, "no_cfunc_wrapper": True}
helper = njit(cache=True, fastmath=KERNEL_FASTMATH, forceinline=True, **_NO_ENTRY)
_jit = helper

#: The decorator of the per-agent body of a `prange` kernel (`rollout.rollout_agent`, `plant._step_one`,
#: `follower._control_one`): the kernels' fast-math flags, no Python or C entry (only compiled code calls it), not
#: inlined (numba's parfor analysis cannot see through the inlined tuple code).
agent_body = njit(cache=True, fastmath=KERNEL_FASTMATH, **_NO_ENTRY)


@_jit
def const(x):
    """A constant: value x, all derivatives zero."""
    return (x, 0.0, 0.0, 0.0, 0.0)


# an explicit signature: otherwise each literal slot number the rollout passes is a specialization of its own
@njit("UniTuple(float64, 5)(float64, int64)", cache=True, fastmath=KERNEL_FASTMATH, forceinline=True, **_NO_ENTRY)
def seed(x, k):
    """The independent variable number k (0..3) with value x: derivative 1 in slot k."""
    return (x, 1.0 if k == 0 else 0.0, 1.0 if k == 1 else 0.0, 1.0 if k == 2 else 0.0, 1.0 if k == 3 else 0.0)


@_jit
def add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3], a[4] + b[4])


@_jit
def sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2], a[3] - b[3], a[4] - b[4])


@_jit
def neg(a):
    return (-a[0], -a[1], -a[2], -a[3], -a[4])


@_jit
def addc(a, c):
    """a + c for a plain float c."""
    return (a[0] + c, a[1], a[2], a[3], a[4])


@_jit
def scale(a, c):
    """c · a for a plain float c."""
    return (c * a[0], c * a[1], c * a[2], c * a[3], c * a[4])


@_jit
def mul(a, b):
    return (
        a[0] * b[0],
        a[1] * b[0] + a[0] * b[1],
        a[2] * b[0] + a[0] * b[2],
        a[3] * b[0] + a[0] * b[3],
        a[4] * b[0] + a[0] * b[4],
    )


@_jit
def chain(a, f, df):
    """f(a) given the value f = f(a[0]) and the slope df = f'(a[0])."""
    return (f, df * a[1], df * a[2], df * a[3], df * a[4])


@_jit
def div(a, b):
    inv = 1.0 / b[0]
    q = a[0] * inv
    return (
        q,
        (a[1] - q * b[1]) * inv,
        (a[2] - q * b[2]) * inv,
        (a[3] - q * b[3]) * inv,
        (a[4] - q * b[4]) * inv,
    )


@_jit
def sin(a):
    return chain(a, math.sin(a[0]), math.cos(a[0]))


@_jit
def cos(a):
    return chain(a, math.cos(a[0]), -math.sin(a[0]))


@_jit
def sqrt(a):
    r = math.sqrt(a[0])
    return chain(a, r, 0.5 / r)


@_jit
def tanh(a):
    t = math.tanh(a[0])
    return chain(a, t, 1.0 - t * t)


@_jit
def clip(a, lo, hi):
    """Saturation: the derivative is zero where the bound is active (exact almost everywhere)."""
    if a[0] > hi:
        return const(hi)
    if a[0] < lo:
        return const(lo)
    return a


@_jit
def saturate_pair(v, w, v_max, w_max, wheel_max, half_axle):
    """(s v, s w) with s = min(1, v_max/|v|, w_max/|w|, wheel_max/(|v| + half_axle |w|)): all inside their
    bounds, their ratio kept.

    The last bound is a differential drive's: its wheels move at v ± ω b/2 (b the axle length, half_axle = b/2)
    and each at most wheel_max [m/s] (inf: no wheel limit). Scaling a unicycle's (v, ω) together keeps the
    curvature of its path, and for the ε-point map of eq. (9) it keeps the *direction* of the commanded ε-point
    velocity (only its speed drops). The slope of the active branch is exact (almost everywhere), like a clip's.
    """
    av = abs(v[0])
    aw = abs(w[0])
    wheel = av + half_axle * aw
    if av <= v_max and aw <= w_max and wheel <= wheel_max:
        return v, w
    # the wheel bound binds first when its ratio is the smallest (never with wheel_max = inf: inf · 0 is nan)
    if wheel_max * av < v_max * wheel and wheel_max * aw < w_max * wheel:
        s = div(const(wheel_max), add(v if v[0] > 0.0 else neg(v), scale(w if w[0] > 0.0 else neg(w), half_axle)))
        return mul(v, s), mul(w, s)
    if av * w_max >= aw * v_max:  # v binds first: s = v_max / |v|, and v lands on its bound exactly
        s = div(const(v_max), v if v[0] > 0.0 else neg(v))
        vs = mul(v, s)
        return (math.copysign(v_max, v[0]), vs[1], vs[2], vs[3], vs[4]), mul(w, s)
    s = div(const(w_max), w if w[0] > 0.0 else neg(w))
    ws = mul(w, s)
    return mul(v, s), (math.copysign(w_max, w[0]), ws[1], ws[2], ws[3], ws[4])


@_jit
def smoothstep(a):
    """S(s) = 3s² − 2s³ on [0, 1], 0 below, 1 above: C¹, the blend of the obstacle field."""
    s = a[0]
    if s <= 0.0:
        return const(0.0)
    if s >= 1.0:
        return const(1.0)
    return chain(a, s * s * (3.0 - 2.0 * s), 6.0 * s * (1.0 - s))


@_jit
def hinge_sq(a):
    """½ max(0, a)²: C¹, its slope max(0, a) is bounded wherever a is."""
    if a[0] <= 0.0:
        return const(0.0)
    return chain(a, 0.5 * a[0] * a[0], a[0])


@_jit
def arc_terms(a):
    """(sin a / a, (1 − cos a) / a), the two coefficients of motion along an arc of turn angle a.

    Both are smooth through a = 0; series are used for |a| ≤ SERIES_TURN, where the closed forms lose
    digits to cancellation (truncation error there below 1e-19 relative, in value and slope).
    """
    S, C, _, _ = arc_terms_trig(a)
    return S, C


#: Below this |turn angle| [rad] `arc_terms_trig` evaluates truncated Taylor series (no sin/cos calls, no
#: division): at 0.25 the first omitted terms are below 1e-19 relative. Every rollout and plant step of the
#: built-ins turns by at most ω_max dt = 4 · 0.05 = 0.2 rad.
SERIES_TURN = 0.25
_F = tuple(1.0 / math.factorial(k) for k in range(17))
# the same numbers as module floats, which numba folds into the code as constants (indexing the tuple inside a
# kernel builds the tuple of 17 constants at each use: _arc_series compiled in 0.6 s instead of 0.37)
_F2, _F3, _F4, _F5, _F6, _F7, _F8, _F9, _F10, _F11, _F12, _F13, _F14, _F15, _F16 = _F[2:]


@_jit
def _arc_series(x):
    """(S, dS/dx, C, dC/dx, sin x, cos x) for |x| ≤ SERIES_TURN, by Horner in x² (S = sin x / x, C = (1 − cos x)/x)."""
    u = x * x
    S = 1.0 - u * (_F3 - u * (_F5 - u * (_F7 - u * (_F9 - u * (_F11 - u * (_F13 - u * _F15))))))
    dS = -x * (2 * _F3 - u * (4 * _F5 - u * (6 * _F7 - u * (8 * _F9 - u * (10 * _F11 - u * (
        12 * _F13 - u * 14 * _F15))))))  # fmt: skip
    Cx = _F2 - u * (_F4 - u * (_F6 - u * (_F8 - u * (_F10 - u * (_F12 - u * (_F14 - u * _F16))))))
    dC = _F2 - u * (3 * _F4 - u * (5 * _F6 - u * (7 * _F8 - u * (9 * _F10 - u * (11 * _F12 - u * (
        13 * _F14 - u * 15 * _F16))))))  # fmt: skip
    return S, dS, x * Cx, dC, x * S, 1.0 - u * Cx


@_jit
def arc_terms_trig(a):
    """(sin a / a, (1 − cos a) / a, sin a, cos a): `arc_terms` and the rotation by a.

    Series below SERIES_TURN (where the closed forms also lose digits to cancellation), closed forms above.
    """
    x = a[0]
    if abs(x) <= SERIES_TURN:
        S, dS, C, dC, sx, cx = _arc_series(x)
    else:
        sx = math.sin(x)
        cx = math.cos(x)
        S = sx / x
        dS = (x * cx - sx) / (x * x)
        C = (1.0 - cx) / x
        dC = (x * sx - (1.0 - cx)) / (x * x)
    return chain(a, S, dS), chain(a, C, dC), chain(a, sx, cx), chain(a, cx, -sx)


@_jit
def rotate(c, s, cr, sr):
    """(cos(ψ + r), sin(ψ + r)) from (cos ψ, sin ψ) and (cos r, sin r), by angle addition; duals."""
    return sub(mul(c, cr), mul(s, sr)), add(mul(s, cr), mul(c, sr))
