"""The batch step of the paper's ADP laws written for numpy: fewer, larger array operations.

:func:`~adp_service.core.step.batch_step` runs the generic law of :mod:`.laws` element-wise on
arrays: some 150 numpy calls on arrays of N, each cheap but each paying numpy's dispatch, which
is most of the step's cost for N in the thousands when the caches are cold (one frame every
8 ms).  :class:`FusedADP` is the same arithmetic for the ADP laws with the paper's critic
(:class:`~adp_service.core.laws.ADPFixedTime`, either cube, and
:class:`~adp_service.core.laws.ADPUUB`), the three components of the robust term and the six
weight derivatives each done as one operation on a (3, N) or (6, N) array, the heading wrap
skipped when every heading is already in range, and the weights integrated in place.  Every
element goes through the same operations in the same order as in the generic law (at most the
two operands of a product or a sum swapped), so the results are the same floats (a test holds
them equal to batch_step's); pure, no I/O.  :meth:`FusedADP.command` gives the commands and the
tracking error, :meth:`FusedADP.weights` the weights' update from them: a caller may send the
commands before it spends the time on the weights.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .geometry import wrap_angle
from .laws import _ADP, Law
from .ops import NUMPY, FloatArray, Num
from .plant import DiffDrive, Limits, saturate

__all__ = ["FusedADP", "fused_step", "saturate_batch"]

_PI = math.pi
_SIDES = np.array([[-1.0], [1.0]])  # left, right


def _column(gains: Sequence[float]) -> FloatArray:
    """One gain per error row, as a (3, 1) column that multiplies a (3, N) array row-wise."""
    return np.array(gains, float).reshape(3, 1)


class FusedADP:
    """``batch_step(law, pose, ref, W, dt)`` without the probe, for an ADP law with the paper's
    critic; call :func:`fused_step` for the law's kernel (None for the others)."""

    def __init__(self, law: _ADP) -> None:
        if law._hjb or law.n_weights != 6:
            raise ValueError(f"{law.name}: the fused step needs the paper's critic")
        self.law = law
        self._ft = law.fixed_time
        self._norm = law._norm_cube
        self._lam = _column(law._lam)
        self._mu = _column(law._mu)
        self._al = _column(law._alpha)
        self._be = _column(law._beta)
        self._mu_al = _column([m + a for m, a in zip(law._mu, law._alpha)])
        self._G = np.array(law._G, float).reshape(6, 1)

    def __call__(
        self,
        x: FloatArray,
        y: FloatArray,
        theta: FloatArray,
        ref: Sequence[Num],
        W: FloatArray,
        dt: Num,
        inplace: bool = False,
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """(v, w, W_new, z) as batch_step gives them; ``ref`` rows x_r, y_r (arrays or floats),
        theta_r, v_r, w_r (floats or arrays).  ``inplace``: W_new is ``W`` itself, updated.

        :meth:`command` then :meth:`weights`: a caller that needs the commands first (to send
        them) may call the two itself, the weights later, with ``W`` unchanged between."""
        v, w, Z = self.command(x, y, theta, ref, W)
        return v, w, self.weights(Z, W, dt, inplace), Z

    def command(
        self, x: FloatArray, y: FloatArray, theta: FloatArray, ref: Sequence[Num], W: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(v, w, z) of :meth:`__call__`: the commands and the tracking error, without the
        weight update (which needs only ``z``, ``W`` and ``dt``: :meth:`weights`)."""
        law = self.law
        xr, yr, thr, v_r, w_r = ref
        n = W.shape[1]
        # Every product and sum of the generic law in its order, written into a few buffers
        # (the operands of a product or of a sum may swap: the same float); A a scratch one.
        Z = np.empty((3, n))
        A = np.empty((3, n))
        zx, zy, zt = Z
        a0, a1, a2 = A
        # tracking error (geometry.tracking_error), rows of one (3, N) array
        c, s = np.cos(theta), np.sin(theta)
        dx, dy = xr - x, yr - y
        np.multiply(c, dx, out=zx)
        np.multiply(s, dy, out=a0)
        zx += a0
        np.multiply(c, dy, out=zy)  # -s dx + c dy: the same float as c dy - s dx
        np.multiply(s, dx, out=a0)
        zy -= a0
        np.subtract(thr, theta, out=zt)
        if not np.abs(zt).max() < _PI:  # inside (-pi, pi]: wrap_angle leaves it as it is
            zt[:] = wrap_angle(zt.copy())
        ir1, ir2 = law._ir1, law._ir2
        # the critic's gradient, rows gx = 2 zx W0 + zy W3 + zt W5, gy = 2 zy W1 + zx W3 + zt W4,
        # gt = 2 zt W2 + zy W4 + zx W5: each a sum of three products, in that order
        g = 2.0 * Z
        g *= W[:3]
        np.multiply(Z[1::-1], W[3], out=A[:2])  # the 2nd products: zy W3, zx W3, zy W4
        np.multiply(zy, W[4], out=a2)
        g += A
        np.multiply(zt, W[5:3:-1], out=A[:2])  # the 3rd ones: zt W5, zt W4, zx W5
        np.multiply(zx, W[5], out=a2)
        g += A
        gx, gy, gt = g
        v_hat = 0.5 * ir1 * gx
        w_hat = zy * gx  # -1/2 ir2 (zy gx - zx gy - gt)
        np.multiply(zx, gy, out=a0)
        w_hat -= a0
        w_hat -= gt
        w_hat *= -0.5 * ir2
        # the robust term h, its three components at once
        np.multiply(Z, law._irho, out=A)
        np.tanh(A, out=A)
        h = self._lam * A
        if self._ft:
            np.multiply(self._mu, Z, out=A)
            h += A
            np.abs(Z, out=A)  # sign(z) |z|^e
            A **= law._e
            A *= np.sign(Z)
            A *= self._al
            h += A
            np.multiply(self._be, Z, out=A)
            A *= Z
            A *= Z
            h += A
        else:
            np.multiply(self._mu_al, Z, out=A)
            h += A
        h0, h1, h2 = h
        d = np.multiply(zx, zx)  # 1 / (1 + zx^2)
        d += 1.0
        np.divide(1.0, d, out=d)
        v = np.cos(zt)  # v_r cos(zt) + v_hat + h0 + (zx zy h1 + zy h2) d
        v *= v_r
        v += v_hat
        v += h0
        np.multiply(zx, zy, out=a0)
        a0 *= h1
        np.multiply(zy, h2, out=a1)
        a0 += a1
        a0 *= d
        v += a0
        w = w_hat  # w_r + w_hat + (zx h1 + h2) d
        w += w_r
        np.multiply(zx, h1, out=a0)
        a0 += h2
        a0 *= d
        w += a0
        return v, w, Z

    def weights(self, Z: FloatArray, W: FloatArray, dt: Num, inplace: bool = False) -> FloatArray:
        """W_new of :meth:`__call__` from the tracking error ``Z`` that :meth:`command` gave
        for these weights ``W``; ``inplace``: ``W`` itself, updated."""
        law = self.law
        ir1, ir2 = law._ir1, law._ir2
        zx, zy, zt = Z
        n = Z.shape[1]
        # weight update: s = B R^-1 B^T z, e = dphi s (laws._ADP.__call__), six rows at once
        S = np.empty((3, n))
        s0, s1, s2 = S
        np.multiply(zx, ir1, out=s0)
        s0 -= zy * zt * ir2
        np.multiply(zx * zt, ir2, out=s1)
        np.multiply(zt, ir2, out=s2)
        E = np.empty((6, n))
        np.multiply(Z, S, out=E[:3])
        # e3 = (zy s0 + zx s1) / 2, e4 = (zt s1 + zy s2) / 2, e5 = (zt s0 + zx s2) / 2: the
        # first products (zy s0, zt s1, zt s0) into E, the second (zx s1, zy s2, zx s2) into P
        np.multiply(zy, s0, out=E[3])
        np.multiply(zt, S[1::-1], out=E[4:])
        P = np.empty((3, n))
        np.multiply(zx, s1, out=P[0])
        np.multiply(Z[1::-1], s2, out=P[1:])
        E[3:] += P
        E[3:] *= 0.5
        k1, k2 = law._k1, law._k2
        if not self._ft or self._norm:
            if self._ft:
                # |W|^2 row after row from W0 (a reduction across rows adds them in order)
                cw = k1 + k2 * (W * W).sum(axis=0)
            else:
                cw = k1
            E -= cw * W
        else:
            E -= (k1 + k2 * W * W) * W
        E *= self._G
        E *= dt
        if inplace:
            W += E
            return W
        return W + E


def fused_step(law: Law) -> FusedADP | None:
    """The fused kernel of ``law``, or None when it has none (other laws and critics)."""
    if isinstance(law, _ADP) and not law._hjb and law.n_weights == 6:
        return FusedADP(law)
    return None


def saturate_batch(
    v: FloatArray, w: FloatArray, limits: Limits, drive: DiffDrive
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """``saturate(v, w, limits, drive, ops=NUMPY)`` without the rate limits (``prev`` None)
    and without ``clipped``: (v, w, w_left, w_right), the same floats in fewer numpy calls.
    Arrays with a non-finite entry take the generic limiter (which stops those robots)."""
    if not (np.isfinite(v).all() and np.isfinite(w).all()):
        s = saturate(v, w, limits, drive, ops=NUMPY)
        return s.v, s.w, s.w_left, s.w_right
    vm, wm = limits.v_max, limits.w_max
    v = np.minimum(np.maximum(v, -vm), vm)  # np.clip's values, without its wrapper
    w = np.minimum(np.maximum(w, -wm), wm)
    half = 0.5 * w * drive.track_width
    # the wheels (v - half, v + half) / r as one (2, N) array: v + (-half) is v - half exactly
    wheels = (v + _SIDES * half) * (1.0 / drive.wheel_radius)
    lim = limits.wheel_max
    if lim is not None:
        peak = np.abs(wheels).max(axis=0)
        if (peak > lim).any():
            k = np.where(peak > lim, lim / np.maximum(peak, 1e-300), 1.0)
            wheels *= k
            v, w = v * k, w * k
    return v, w, wheels[0], wheels[1]
