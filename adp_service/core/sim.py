"""Two simulations of the same closed loop.

* :func:`simulate_continuous` is the paper's own reading: plant, reference,
  critic weights and both cost integrals as one ODE, integrated by an
  adaptive stiff solver (scipy's LSODA by default, which switches to
  BDF where the loop is stiff), stopping at every
  jump of the reference and every period boundary.
* :func:`simulate_sampled` is the live loop: the controller runs at a fixed
  rate with zero-order hold (one :func:`~adp_service.core.step.control_step`
  and one :func:`~adp_service.core.plant.saturate` a tick, as in the node),
  the weights are integrated at that rate, the plant is integrated exactly
  between ticks, and saturation, pose noise and latency are options.

Both return a :class:`SimResult`.  Pure computation, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .geometry import Error, tracking_error
from .laws import Law
from .metrics import PAPER_PERIODS, error_cost_rate, period_integral, settle_time
from .ops import FloatArray
from .plant import DiffDrive, Limits, saturate, unicycle_step
from .reference import RefSample, Trajectory, hold_sample
from .step import control_step

__all__ = [
    "SimResult",
    "simulate_sampled",
    "simulate_continuous",
    "SimulationDiverged",
    "RateCheck",
    "rate_check",
]


class SimulationDiverged(RuntimeError):
    """The closed loop blew up (non-finite state or solver failure)."""


@dataclass
class SimResult:
    """A closed-loop run, sampled on a uniform grid.

    Attributes
    ----------
    controller, mode : str
        Law name and ``"continuous"`` or ``"sampled"``.
    t : array (N,)
        Times, s.
    pose, ref : array (N, 3)
        Robot and reference pose (x m, y m, theta rad).
    z : array (N, 3)
        True tracking error (3).
    u : array (N, 2)
        Applied input (v m/s, w rad/s); in sampled mode, the command held from t[k].
    W : array (N, n_weights)
        Critic weights.
    Jc, Je : array (N,)
        Cumulative control and error cost from t = 0.
    R, Q : tuple
        The weights the costs were computed with.
    diverged : bool
        True if the run stopped early because the state became non-finite or huge.
    """

    controller: str
    mode: str
    t: np.ndarray
    pose: np.ndarray
    ref: np.ndarray
    z: np.ndarray
    u: np.ndarray
    W: np.ndarray
    Jc: np.ndarray
    Je: np.ndarray
    R: tuple[float, ...]
    Q: tuple[float, ...]
    diverged: bool = False
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def err_norm(self) -> FloatArray:
        """Euclidean norm of z at every sample (mixes metres and radians, as the paper's |z|)."""
        n: FloatArray = np.linalg.norm(self.z, axis=1)
        return n

    def indexes(
        self, periods: Mapping[str, tuple[float, float]] = PAPER_PERIODS
    ) -> dict[str, tuple[float, float]]:
        """``{period: (J_c, J_e)}`` over the named periods."""
        return {
            k: (period_integral(self.t, self.Jc, p), period_integral(self.t, self.Je, p))
            for k, p in periods.items()
        }

    def settle_time(self, threshold: float = 0.05) -> float | None:
        """First time after which |z| stays below ``threshold`` (None: never, or diverged)."""
        if self.diverged:
            return None
        return settle_time(self.t, self.err_norm, threshold)

    @property
    def peak_v(self) -> float:
        return float(np.max(np.abs(self.u[:, 0])))

    @property
    def peak_w(self) -> float:
        return float(np.max(np.abs(self.u[:, 1])))


_HUGE = 1e6


def simulate_sampled(
    law: Law,
    reference: Trajectory,
    x0: Sequence[float],
    duration: float,
    rate: float = 100.0,
    *,
    R: Sequence[float] = (2.0, 2.0),
    Q: Sequence[float] = (10.0, 10.0, 10.0),
    W0: Sequence[float] | None = None,
    limits: Limits | None = None,
    drive: DiffDrive | None = None,
    noise_std: Sequence[float] = (0.0, 0.0, 0.0),
    latency: float = 0.0,
    seed: int = 0,
) -> SimResult:
    """Simulate the sampled loop: controller at ``rate`` Hz, zero-order hold.

    Parameters
    ----------
    law, reference, x0, duration
        The controller, the reference, the robot's initial pose and the horizon (s).
    rate : float
        Controller rate, Hz; the plant is integrated exactly over each 1/rate.
    R, Q : diagonals
        Cost weights of J_c and J_e.
    W0 : weights or None
        Initial critic weights (default: the law's own).
    limits, drive : Limits, DiffDrive or None
        With ``limits`` the command is saturated (value, wheel speed and, if set,
        acceleration) before it is applied; ``drive`` defaults to a Kobuki base.
    noise_std : (float, float, float)
        Standard deviation of Gaussian noise on the measured x, y (m), theta (rad).
    latency : float
        Age of the pose the controller sees, s (rounded to whole ticks).
    seed : int
        Seed of the noise generator.

    The costs are those of the true error and the applied input; J_c is exact
    under zero-order hold, J_e is the trapezoid of z^T Q z at the ticks.
    """
    if not rate > 0 or not duration > 0:
        raise ValueError("rate and duration must be positive")
    dt = 1.0 / rate
    n = int(round(duration * rate)) + 1
    delay = int(round(latency * rate))
    drive = drive or DiffDrive()
    rng = np.random.default_rng(seed)
    noisy = any(s > 0 for s in noise_std)
    noise_rows: list[list[float]] = (
        (rng.normal(0.0, 1.0, size=(n, 3)) * np.asarray(noise_std)).tolist() if noisy else []
    )
    W = tuple(law.initial_weights() if W0 is None else W0)
    nw = len(W)

    # History as Python lists of floats (the law then runs on floats, not
    # numpy scalars, which is twice as fast); arrays are built once at the end.
    poses: list[tuple[float, float, float]] = []
    refs: list[tuple[float, float, float]] = []
    zs: list[tuple[float, float, float]] = []
    us: list[tuple[float, float]] = []
    Ws: list[tuple[float, ...]] = []
    Jcs: list[float] = []
    Jes: list[float] = []
    x, y, th = (float(c) for c in x0)
    prev = (0.0, 0.0)
    jc = je = 0.0
    last_e = None
    diverged = False
    R0, R1 = R
    Q0, Q1, Q2 = Q
    # Ticks that land on a jump of the reference velocities (hold_sample is needed only there).
    jumps = {
        int(round(b * rate))
        for b in reference.breakpoints
        if abs(b * rate - round(b * rate)) < 1e-6
    }
    sample = reference.sample
    for k in range(n):
        tk = k * dt
        p = (x, y, th)
        poses.append(p)
        r = hold_sample(reference, tk) if k in jumps else sample(tk)
        refs.append((r[0], r[1], r[2]))  # plain tuples: numpy converts them 3x faster
        last = k == n - 1
        if last:
            z = tracking_error(x, y, th, r[0], r[1], r[2])
        elif delay or noisy:
            z = tracking_error(x, y, th, r[0], r[1], r[2])
            mx, my, mt = poses[max(k - delay, 0)]
            if noisy:
                nx, ny, nt = noise_rows[k]
                mx, my, mt = mx + nx, my + ny, mt + nt
            v, w, W_next, _ = control_step(law, (mx, my, mt), r, W, dt, t=tk)
        else:  # the pose measured is the true one: the step's error is the true error
            v, w, W_next, z = control_step(law, p, r, W, dt, t=tk)
        zx, zy, zt = z
        zs.append((zx, zy, zt))
        Ws.append(W)
        e = Q0 * zx * zx + Q1 * zy * zy + Q2 * zt * zt
        if last_e is not None:
            je += 0.5 * (last_e + e) * dt
        last_e = e
        Jcs.append(jc)
        Jes.append(je)
        if last:
            us.append(prev)
            break
        W = W_next
        if limits is not None:
            sat = saturate(v, w, limits, drive, prev, dt)
            v, w = sat.v, sat.w
        # v and w each tick; the weights (which feed v and w) every 32 ticks.
        if not (abs(v) < _HUGE and abs(w) < _HUGE) or (
            k & 31 == 0 and W and not max(map(abs, W)) < _HUGE
        ):
            diverged = True
            us.append((v, w))
            break
        us.append((v, w))
        prev = (v, w)
        jc += (R0 * v * v + R1 * w * w) * dt
        x, y, th = unicycle_step(x, y, th, v, w, dt)
    m = len(poses)
    t = np.arange(m) * dt
    pose = np.array(poses)
    ref_a = np.array(refs)
    z_a = np.array(zs)
    u_a = np.array(us, dtype=float)
    W_a = np.array(Ws, dtype=float).reshape(m, nw)
    Jc = np.array(Jcs)
    Je = np.array(Jes)
    sl = slice(0, m)
    return SimResult(
        law.name,
        "sampled",
        t[sl],
        pose[sl],
        ref_a[sl],
        z_a[sl],
        u_a[sl],
        W_a[sl],
        Jc[sl],
        Je[sl],
        tuple(R),
        tuple(Q),
        diverged,
        {"rate": rate, "latency": latency, "saturate": limits is not None},
    )


def simulate_continuous(
    law: Law,
    reference: Trajectory,
    x0: Sequence[float],
    duration: float,
    *,
    R: Sequence[float] = (2.0, 2.0),
    Q: Sequence[float] = (10.0, 10.0, 10.0),
    W0: Sequence[float] | None = None,
    limits: Limits | None = None,
    drive: DiffDrive | None = None,
    periods: Mapping[str, tuple[float, float]] = PAPER_PERIODS,
    out_rate: float = 100.0,
    method: str = "LSODA",
    rtol: float = 1e-8,
    atol: float = 1e-10,
) -> SimResult:
    """Integrate plant, reference, weights and costs as one ODE.

    The state is ``[x, y, theta, x_r, y_r, theta_r, W..., J_c, J_e]``; the
    reference pose is integrated from its own velocities, as (2) reads.  The
    solver restarts at every reference breakpoint and period boundary so it
    never steps across a jump.  Output is on a uniform grid at ``out_rate`` Hz.
    With ``limits`` the input is saturated in value and wheel speed inside the
    right-hand side (acceleration limits are a sampled-loop notion and ignored).

    The default tolerances keep J_c and J_e stable to better than 3 significant
    figures on both paper scenarios (checked against Radau at rtol 1e-8 and
    LSODA at rtol 1e-10; see tests/unit/test_sim.py).
    """
    from scipy.integrate import solve_ivp  # heavy import, only where needed

    drive = drive or DiffDrive()
    W0 = tuple(law.initial_weights() if W0 is None else W0)
    nw = len(W0)
    r0 = reference.sample(0.0)
    y0 = np.array([*x0, r0.x, r0.y, r0.theta, *W0, 0.0, 0.0], float)
    R0, R1 = R
    iw = slice(6, 6 + nw)

    def control(
        s: FloatArray, tt: float
    ) -> tuple[RefSample, Error, float, float, tuple[float, ...]]:
        x, y, th, xr, yr, thr = s[:6]
        r = reference.sample(tt)
        z = tracking_error(x, y, th, xr, yr, thr)
        v, w, dW = law(z[0], z[1], z[2], r.v, r.w, tuple(s[iw]))
        if law.probe is not None:
            dv, dw = law.probe(tt)
            v, w = v + dv, w + dw
        if limits is not None:
            sat = saturate(v, w, limits, drive)
            v, w = sat.v, sat.w
        return r, z, v, w, dW

    def rhs(tt: float, s: FloatArray) -> FloatArray:
        r, z, v, w, dW = control(s, tt)
        th, thr = s[2], s[5]
        out = np.empty_like(s)
        out[0] = v * math.cos(th)
        out[1] = v * math.sin(th)
        out[2] = w
        out[3] = r.v * math.cos(thr)
        out[4] = r.v * math.sin(thr)
        out[5] = r.w
        out[iw] = dW
        out[-2] = R0 * v * v + R1 * w * w
        out[-1] = error_cost_rate(z[0], z[1], z[2], Q)
        return out

    stops = sorted(
        {0.0, duration}
        | {b for b in reference.breakpoints if 0 < b < duration}
        | {p for per in periods.values() for p in per if 0 < p < duration}
        | ({law.probe.until} if law.probe is not None and 0 < law.probe.until < duration else set())
    )
    n = int(round(duration * out_rate)) + 1
    t_grid = np.linspace(0.0, duration, n)
    states = np.empty((n, y0.size))
    s = y0
    diverged = False
    nfev = 0
    filled = 0
    for a, b in zip(stops[:-1], stops[1:]):
        mask = (t_grid >= a) & (t_grid <= b)
        if filled:
            mask[:filled] = False
        idx = np.nonzero(mask)[0]
        t_eval = (
            np.append(t_grid[idx], b) if not (idx.size and t_grid[idx[-1]] == b) else t_grid[idx]
        )
        sol = solve_ivp(rhs, (a, b), s, method=method, rtol=rtol, atol=atol, t_eval=t_eval)
        nfev += sol.nfev
        if sol.status < 0 or sol.t.size != t_eval.size or not np.all(np.isfinite(sol.y)):
            diverged = True
            break
        states[idx] = sol.y[:, : idx.size].T
        filled = idx[-1] + 1 if idx.size else filled
        s = sol.y[:, -1]
    n_ok = filled
    t_out = t_grid[:n_ok]
    st = states[:n_ok]
    u = np.empty((n_ok, 2))
    z = np.empty((n_ok, 3))
    for k in range(n_ok):
        _, zk, v, w, _ = control(st[k], t_out[k])
        u[k] = (v, w)
        z[k] = zk
    return SimResult(
        law.name,
        "continuous",
        t_out,
        st[:, :3].copy(),
        st[:, 3:6].copy(),
        z,
        u,
        st[:, iw].copy(),
        st[:, -2].copy(),
        st[:, -1].copy(),
        tuple(R),
        tuple(Q),
        diverged,
        {"method": method, "rtol": rtol, "atol": atol, "nfev": nfev},
    )


# --- the start-up rate check (kept self-contained at the end of the module) ----------------------


@dataclass(frozen=True)
class RateCheck:
    """The sampled loop at one rate against continuous time, from :func:`rate_check`.

    Attributes
    ----------
    ok : bool
        Not diverged, and both costs within ``tol`` of continuous time.
    diverged : bool
        The sampled loop blew up.
    rate_hz, tol : float
        The rate checked (Hz) and the relative tolerance.
    Jc, Je : float
        The sampled loop's costs over the horizon.
    Jc_continuous, Je_continuous : float
        The same in continuous time.
    """

    ok: bool
    diverged: bool
    rate_hz: float
    tol: float
    Jc: float
    Je: float
    Jc_continuous: float
    Je_continuous: float

    def describe(self, law_name: str, scenario: str) -> str:
        """One line with the numbers, for a person."""
        head = f"{law_name} at {self.rate_hz:g} Hz"
        if self.diverged:
            return f"{head} diverges on {scenario}; raise the rate or lower the gains"
        return (
            f"{head} on {scenario}: J_e {self.Je:.4g} vs {self.Je_continuous:.4g} "
            f"in continuous time, J_c {self.Jc:.4g} vs {self.Jc_continuous:.4g} "
            f"(tolerance {100 * self.tol:g} %)"
        )


def rate_check(
    law: Law,
    reference: Trajectory,
    x0: Sequence[float],
    duration: float,
    rate_hz: float,
    *,
    R: Sequence[float],
    Q: Sequence[float],
    limits: Limits | None = None,
    tol: float = 0.05,
) -> RateCheck:
    """Does the loop sampled at ``rate_hz`` (Hz) stay within ``tol`` of continuous time?

    Simulates the start from ``x0`` over ``duration`` s once in continuous
    time and once sampled at ``rate_hz`` with zero-order hold, both with
    ``limits`` (None: unsaturated), and compares J_c and J_e over the whole
    horizon (relative, ``tol``).  A pure function: the live node warns with
    the numbers; the study tool's ``rate_check`` is this one.
    """

    def close(a: float, b: float) -> bool:
        return abs(a - b) <= tol * max(abs(b), 1e-9)

    cont = simulate_continuous(law, reference, x0, duration, R=R, Q=Q, limits=limits)
    samp = simulate_sampled(law, reference, x0, duration, rate_hz, R=R, Q=Q, limits=limits)
    jc, je = float(samp.Jc[-1]), float(samp.Je[-1])
    jc0, je0 = float(cont.Jc[-1]), float(cont.Je[-1])
    ok = (not samp.diverged) and close(jc, jc0) and close(je, je0)
    return RateCheck(ok, bool(samp.diverged), float(rate_hz), float(tol), jc, je, jc0, je0)
