"""Exact solution of non-coplanar ideal-MHD Riemann problems (the regular seven-wave case).

Units mu0 = 1 (magnetic pressure B^2/2), ideal gas with adiabatic index ``gamma``; Bx != 0 and
a nonzero tangential field Bt = (By, Bz) on both sides whose directions (or the tangential
velocities) do not lie in one plane.

Method
------
The regular solution has seven waves: fast, rotational, slow, contact, slow, rotational, fast
(any of them may be absent). Fast and slow waves keep the direction of Bt (they are coplanar:
the jump conditions m [v_perp] = Bx [B_perp] = 0 out of the plane of Bt), so each is built by
the coplanar code of ``_riemann`` in the frame of its upstream field. A rotational
discontinuity moving at vx -+ cA (cA = |Bx|/sqrt(rho)) turns Bt by an angle psi at constant
rho, P, vx and |Bt|, with the Walen relation

    [v_t] = +- sign(Bx) [B_t] / sqrt(rho)      (+ for the left-moving wave; vector form)

(Jeffrey & Taniuti 1964; Ryu & Jones 1995, ApJ 442, 228, eq. 3.21). The six unknowns (left
fast strength, psi_L, left slow strength, right slow strength, psi_R, right fast strength)
are found by damped Newton on the continuity of (vx, vy, vz, P, By, Bz) at the contact, as in
Torrilhon (2002, ETH Research Report 2002-06) and Takahashi & Yamada (2013, J. Plasma Phys.
80, 255). Strengths are parametrised as in the coplanar solver (``_magnetosonic_wave``), so
Bt keeps its sign through the fast and slow waves and the frames follow the field.

Only the regular solution is sought; it is unique where it exists (Torrilhon 2003). Close to
coplanar data with a reversed Bt the rotation angle approaches 180 degrees, and the solution
does not tend to the compound-wave solution that ``_riemann`` returns for exactly coplanar
data (the coplanar problem is ill-posed there; numerical schemes converge slowly between the
two). Compound waves, switch-on/off waves and vacuum are not handled (NotImplementedError).
"""

from __future__ import annotations

import math

import numpy as np

from ._riemann import (
    _DU_COARSE,
    _DU_FINE,
    _contact,
    _Frame,
    _inadmissible,
    _Infeasible,
    _magnetosonic_wave,
    _mirror,
    _mirror_wave,
    _newton,
    _polish,
    _PState,
    _Solution,
    _Wave,
    _with_perp,
)

__all__ = ["solve_noncoplanar"]


def _rotation(pre: _PState, frame: _Frame, psi: float, Bx: float) -> tuple[_Wave, _Frame]:
    """Left-moving rotational discontinuity turning Bt by psi (radians) from ``pre``.

    In the frame e of ``pre`` (field Bt e, velocity vt e + v_perp e_perp, e_perp = e rotated by
    +90 degrees about x), the downstream field is Bt e' with e' = cos psi e + sin psi e_perp,
    and the Walen relation v' = v + sign(Bx) (B' - B)/sqrt(rho) gives, in the frame e',
      vt' = vt cos psi + v_perp sin psi + sign(Bx) Bt (1 - cos psi)/sqrt(rho),
      v_perp' = -vt sin psi + v_perp cos psi + sign(Bx) Bt sin psi / sqrt(rho).
    rho, P, vx and Bt (in its own frame) are unchanged; the speed is vx - |Bx|/sqrt(rho).
    Returns the wave (left state in ``frame``, right state in the new frame) and the new frame.
    """
    c, s = math.cos(psi), math.sin(psi)
    sq = math.sqrt(pre.rho)
    walen = math.copysign(1.0, Bx) * pre.Bt / sq
    vt = pre.vt * c + frame.v_perp * s + walen * (1.0 - c)
    v_perp = -pre.vt * s + frame.v_perp * c + walen * s
    new = _Frame(frame.ey * c - frame.ez * s, frame.ez * c + frame.ey * s, v_perp)
    post = pre._replace(vt=vt)
    speed = pre.vx - abs(Bx) / sq
    return _Wave("rotational", pre, post, speed, speed), new


def _side(pre: _PState, frame: _Frame, q_fast, psi, q_slow, Bx, gamma, du):
    """Left-moving fast wave, rotational discontinuity and slow wave from ``pre``.

    Returns (waves left to right, frames of the len(waves) + 1 states left to right).
    """
    waves = list(_magnetosonic_wave(pre, q_fast, True, Bx, gamma, du))
    frames = [frame] * (len(waves) + 1)
    mid = waves[-1].right if waves else pre
    if psi != 0.0:
        rot, frame = _rotation(mid, frame, psi, Bx)
        waves.append(rot)
        frames.append(frame)
        mid = rot.right
    slow = _magnetosonic_wave(mid, q_slow, False, Bx, gamma, du)
    return waves + slow, frames + [frame] * len(slow)


class _Problem:
    """The two outer states in their field frames and the wave construction for strengths
    p = (q_fastL, psi_L, q_slowL, q_slowR, psi_R, q_fastR)."""

    def __init__(self, sL: dict, sR: dict, gamma: float):
        self.Bx, self.gamma = sL["Bx"], gamma
        self.fL = _with_perp(_Frame.along(sL["By"], sL["Bz"]), sL)
        self.fR = _with_perp(_Frame.along(sR["By"], sR["Bz"]), sR)
        self.L, self.R = self.fL.project(sL)[0], self.fR.project(sR)[0]

    def waves(self, p, du):
        """(left waves, left frames, right waves, right frames), each left to right; the last
        left frame and the first right frame are those of the states beside the contact."""
        Bx, gamma = self.Bx, self.gamma
        left, fl = _side(self.L, self.fL, p[0], p[1], p[2], Bx, gamma, du)
        right, fr = _side(_mirror(self.R), self.fR, p[5], p[4], p[3], -Bx, gamma, du)
        return left, fl, [_mirror_wave(w) for w in right[::-1]], fr[::-1]

    def mismatch(self, p, du) -> np.ndarray:
        """Jumps of (vx, vy, vz, P, By, Bz) across the contact (zero for the solution)."""
        try:
            left, fl, right, fr = self.waves(p, du)
        except (ArithmeticError, ValueError) as exc:
            raise _Infeasible("the wave strengths give no physical state") from exc
        a = left[-1].right if left else self.L
        b = right[0].left if right else self.R
        fa, fb = fl[-1].full(*a, self.Bx), fr[0].full(*b, self.Bx)
        return np.array([fa[k] - fb[k] for k in ("vx", "vy", "vz", "P", "By", "Bz")])


def _starts(prob: _Problem) -> list[np.ndarray]:
    """Newton starting points: no fast or slow waves and the angle between the outer fields
    split between the two rotational discontinuities in a few ways (both senses)."""
    theta = math.atan2(prob.fR.ez, prob.fR.ey) - math.atan2(prob.fL.ez, prob.fL.ey)
    theta = math.remainder(theta, 2.0 * math.pi)  # in [-pi, pi]
    out = []
    for total in (theta, theta - math.copysign(2.0 * math.pi, theta)):
        for share in (0.5, 1.0, 0.0, 0.25, 0.75):
            out.append(np.array([0.0, share * total, 0.0, 0.0, (share - 1.0) * total, 0.0]))
    return out


def solve_noncoplanar(sL: dict, sR: dict, gamma: float) -> _Solution:
    """The regular seven-wave solution for full states sL, sR (dicts of _KEYS; Bx != 0 and
    nonzero tangential fields on both sides).

    Newton (coarse rarefaction grid, tolerance 1e-11) from the starting points of ``_starts``,
    then a chord polish on the fine grid; the first admissible solution (Lax conditions of
    every shock, wave ordering, contact mismatch < 1e-10) is returned.

    Raises:
        NotImplementedError: no admissible regular solution was found.
    """
    prob = _Problem(sL, sR, gamma)
    failures = []
    for start in _starts(prob):
        try:
            p, jac = _newton(lambda q: prob.mismatch(q, _DU_COARSE), start, tol=1e-11)
            if jac is not None:
                p = _polish(lambda q: prob.mismatch(q, _DU_FINE), p, jac)
            err = float(np.max(np.abs(prob.mismatch(p, _DU_FINE))))
            if err > 1e-10:
                raise _Infeasible(f"contact mismatch {err:.1e}")
        except _Infeasible as exc:
            failures.append(str(exc))
            continue
        left, fl, right, fr = prob.waves(p, _DU_FINE)
        a = left[-1].right if left else prob.L
        b = right[0].left if right else prob.R
        waves = [*left, _contact(a, b), *right]
        bad = _inadmissible(waves)
        if bad:
            failures.append(bad)
            continue
        frames = (*fl, *fr)
        return _Solution(waves, frames[0], frames[-1], prob.Bx, gamma, state_frames=frames)
    raise NotImplementedError(
        "mhd_riemann: no admissible regular (fast, rotational, slow, contact, slow, "
        "rotational, fast) solution for these non-coplanar states; compound and switch-on/off "
        "waves are not supported for non-coplanar data. Details: "
        + "; ".join(dict.fromkeys(failures))
    )

