"""Simulated robots in real time: a base integrated on absolute deadlines, and its motion-capture
model.

:class:`SimulatedRobot` is a base as the robot end of a link drives it
(``state``, ``apply``, ``halt``, ``summary``: see
:class:`robot_bridge.links.udp.robot.RobotEnd`), plus ``true_pose`` for the mocap
feed.  :class:`Physics` integrates any number of them at
``sim.physics_rate_hz`` on absolute monotonic deadlines; late ticks are
caught up (so simulated time follows the wall clock) and counted.
"""

from __future__ import annotations

import threading
import time

from adp_service.config import Config, RobotConfig

from .base import BaseParams, SimBase, final_summary
from .mocap import MocapModel

__all__ = ["SimulatedRobot", "PhysicsClock", "Physics", "log_stalled"]

_MAX_CATCHUP = 5000  # physics ticks integrated at once after a stall; beyond, time is skipped


class SimulatedRobot:
    """One simulated base under a lock, with its mocap model.  Thread-safe.

    Parameters
    ----------
    cfg : Config
        ``[sim]`` (slip, disturbance, noise, physics rate) and the start pose.
    robot : RobotConfig
        Geometry and wheel limit.
    index : int
        The robot's index in the config: its own mocap random stream.
    """

    name = "sim"

    def __init__(self, cfg: Config, robot: RobotConfig, index: int):
        self.cfg = robot
        self.id = robot.id
        self.lock = threading.Lock()
        self.base = SimBase(BaseParams.from_config(robot, cfg.sim), cfg.x0(robot))
        self.step_mono = time.monotonic()  # monotonic time the base state stands for, s
        self.model = MocapModel(cfg.sim, index)
        self.physics_rate_hz = cfg.sim.physics_rate_hz
        self._ahead_max = 2.0 / cfg.sim.physics_rate_hz  # s

    def state(self):
        """The base's state (true pose, odometry, wheel angles)."""
        with self.lock:
            return self.base.state

    def true_pose(self) -> tuple[float, float, float]:
        """The true pose now (m, m, rad), the wheels held since the last physics tick.

        Extrapolated at most two physics periods: a physics loop further
        behind (the process was stalled) is about to catch up, watchdog
        included, and the pose must not run ahead of what it will find.
        """
        with self.lock:
            return self.base.pose_ahead(min(time.monotonic() - self.step_mono, self._ahead_max))

    def apply(self, cmd) -> None:
        """Set the wheels from an accepted command (zero for a stop)."""
        with self.lock:
            if cmd.stop:
                self.base.set_wheels(0.0, 0.0)
            else:
                self.base.set_wheels(cmd.w_left, cmd.w_right)

    def halt(self) -> None:
        """Zero the wheels."""
        with self.lock:
            self.base.set_wheels(0.0, 0.0)

    def run(self, halt: threading.Event) -> None:
        """Thread body: this robot's own physics loop (``robot-bridge agent`` with
        ``base = "sim"``)."""
        Physics([self], self.physics_rate_hz).run(halt)

    def summary(self) -> dict:
        """Final true pose and odometry, simulated time, poses captured and dropped."""
        with self.lock:
            out = final_summary(self.base.state, self.base.time)
        out["poses_captured"] = self.model.captured
        out["poses_dropped"] = self.model.dropped
        return out


class PhysicsClock:
    """The absolute deadlines of a physics loop, and its timing statistics.

    :meth:`wait` sleeps to the next deadline and says how many have passed (``k``; more than
    one after a stall) and how many to integrate (``n``: at most :data:`_MAX_CATCHUP`, the rest
    skipped), :meth:`due` the same for a loop that waits on something else as well (the sim
    fleet's sockets); :meth:`advance` moves past them.  Late ticks are counted, so simulated
    time follows the wall clock.

    Parameters
    ----------
    rate_hz : float
        Integration rate, Hz.
    """

    def __init__(self, rate_hz: float):
        self.period = 1.0 / rate_hz
        self.next_t = time.monotonic() + self.period
        self.ticks = 0
        self.late_ticks = 0
        self.skipped = 0
        self.max_late_ms = 0.0

    def start(self) -> float:
        """Start now: the monotonic time (s) the robots' state stands for."""
        self.next_t = time.monotonic() + self.period
        return self.next_t - self.period

    def wait(self) -> tuple[float, int, int]:
        """Sleep to the next deadline: (monotonic now s, deadlines passed k, ticks to step n)."""
        delay = self.next_t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        now = time.monotonic()
        return (now, *self.due(now))

    def due(self, now: float) -> tuple[int, int]:
        """At monotonic ``now`` (s), on or after the next deadline: (deadlines passed k, ticks to
        step n), the late ones counted; :meth:`wait` without the sleep."""
        late = now - self.next_t
        k = 1 + max(0, int(late // self.period))  # deadlines passed
        if k > 1:
            self.late_ticks += k - 1
            self.max_late_ms = max(self.max_late_ms, late * 1e3)
        n = min(k, _MAX_CATCHUP)
        self.skipped += k - n
        return k, n

    def stands_for(self, k: int) -> float:
        """The monotonic time (s) the state stands for once the ``k`` deadlines are stepped."""
        return self.next_t + (k - 1) * self.period

    def advance(self, k: int) -> None:
        """Past the ``k`` deadlines :meth:`wait` returned."""
        self.ticks += k
        self.next_t += k * self.period

    def summary(self) -> dict:
        """``{"rate_hz", "ticks", "late_ticks", "skipped_ticks", "max_late_ms"}``."""
        return {
            "rate_hz": 1.0 / self.period,
            "ticks": self.ticks,
            "late_ticks": self.late_ticks,
            "skipped_ticks": self.skipped,
            "max_late_ms": round(self.max_late_ms, 3),
        }


class Physics(PhysicsClock):
    """The physics loop over simulated robots, with its timing statistics.

    Parameters
    ----------
    robots : list of SimulatedRobot
        Stepped together.
    rate_hz : float
        Integration rate, Hz.
    ends : list of RobotEnd, optional
        One per robot, in the same order: the robot ends whose watchdogs are
        checked each tick, before the robots are stepped
        (:meth:`robot_bridge.links.udp.robot.RobotEnd.watchdog`).
        After a stall of the process (ticks to catch up), each is judged on
        the last valid frame seen *before* the stall, so frames read after it
        cannot make up for the time the robot could not read them: a robot
        whose watchdog would have tripped during the stall is stopped before
        the missed ticks are integrated.
    """

    def __init__(self, robots: list[SimulatedRobot], rate_hz: float, ends=()):
        super().__init__(rate_hz)
        self.robots = robots
        self.ends = list(ends)
        if self.ends and len(self.ends) != len(robots):
            raise ValueError("Physics needs one robot end per robot, or none")
        self._seen = [None] * len(
            self.ends
        )  # each end's last valid arrival, as of the previous tick

    def run(self, halt: threading.Event) -> None:
        """Thread body: step every robot each period until ``halt``."""
        period = self.period
        t0 = self.start()
        for r in self.robots:
            r.step_mono = t0
        while not halt.is_set():
            now, k, n = self.wait()
            for end in self.ends:
                end.watchdog(now)
            for i, r in enumerate(self.robots):
                end = self.ends[i] if self.ends else None
                stalled = end is not None and k > 1 and end.gate.watchdog_since(now, self._seen[i])
                with r.lock:  # the stop and the catch-up in one piece: a frame read meanwhile waits
                    if stalled:
                        r.base.set_wheels(0.0, 0.0)
                    for _ in range(n):
                        r.base.step(period)
                    r.step_mono = self.stands_for(k)
                if stalled:
                    log_stalled(end)
                if end is not None:
                    self._seen[i] = end.last_valid()
            self.advance(k)


def log_stalled(end) -> None:
    """The event of a robot end whose watchdog tripped across a stall of this process."""
    end.log.log(
        "watchdog",
        f"no valid frame for {end.gate.cmd_timeout} s across a "
        "stall of this process: robot stopped itself",
        level="warn",
        robot=end.id,
    )
