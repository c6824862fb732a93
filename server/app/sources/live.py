"""The live source: the real drivers polling a Robotino, a Hokuyo and a NorthStar 2.

Threads (all daemons, each with its own timeouts, none waiting on another):

- ``robot``: every ``poll_s`` reads odometry, IR distances and the bumper over REST and
  emits :class:`OdometryReading`, :class:`IrReading` and :class:`BumperReading`; the
  battery every few seconds. The drive command is *not* sent here: the Robotino client's
  own keep-alive thread re-sends it every 100 ms.
- ``laser``: scans from the serial Hokuyo (SCIP 2.0) or the robot's ``/data/scan0``,
  emitted as :class:`LaserScan` with ``t`` the estimated time of the first beam.
- ``northstar``: NorthStar 2 reports, emitted as :class:`HeadingReading`.

A device error never crashes a thread: the device is marked not ok with the cause, the
thread backs off and tries again.

Faults and malformed data (what the session does with them: :mod:`server.app.session`):

- the robot is *critical*: :data:`FAILURES_LIMIT` failed reads in a row (transport or
  HTTP errors; the first is retried at once, so one late answer under load is not a
  loss) mark it not ok (the session stops and faults); a malformed answer (bad JSON,
  wrong shape) is dropped and counted, and only :data:`MALFORMED_LIMIT` in a row mark it
  not ok;
- the laser and the NorthStar are not critical: while lost they are flagged not ok, the
  run goes on (the EKF on odometry alone) and their drivers reconnect by themselves; their
  bad scans and frames are dropped and counted by the drivers and shown here.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from drivers.hokuyo import HokuyoDriver, HokuyoError, HokuyoScan
from drivers.northstar import NorthStarDriver, NorthStarError, NorthStarPose
from drivers.robotino_rest import RestScan, RobotinoClient, RobotinoError
from server.app.sources import Clock, DeviceStatus, Emit
from server.core.events import (
    BumperReading,
    DriveCommand,
    HeadingReading,
    IrReading,
    LaserScan,
    OdometryReading,
)

#: The URG-04LX turns once per 100 ms over 1024 steps.
URG_SCAN_TIME_S = 0.1
URG_STEPS_PER_TURN = 1024
#: This many malformed robot answers in a row mark the robot not ok.
MALFORMED_LIMIT = 5
#: This many failed robot reads in a row (timeouts, refused, HTTP errors) mark it lost.
FAILURES_LIMIT = 2
#: :meth:`LiveSource.close` waits this long [s] in all for its threads (daemons) to end.
JOIN_S = 0.6
#: Causes of a RobotinoError that mean "the robot answered, but nonsense".
_MALFORMED_CAUSES = ("malformed JSON", "unexpected answer")


@dataclass(frozen=True)
class LiveDevices:
    """Where the devices are: the robot's base URL, the laser (a serial port or "rest"),
    the NorthStar's serial port (None: no NorthStar), its room (3-5, or None for the
    strongest spot pair, as the robot's daemon does) and ceiling height."""

    robot_url: str
    laser: str = "rest"
    northstar: str | None = None
    northstar_room: int | None = None
    ceiling_m: float = 2.8
    ir_unit: str = "m"
    poll_s: float = 0.05


class LiveSource:
    """See the module docstring."""

    name = "live"

    def __init__(self, devices: LiveDevices) -> None:
        self.config = devices
        self.robot = RobotinoClient(devices.robot_url, ir_unit=devices.ir_unit)
        self._hokuyo: HokuyoDriver | None = None
        self._northstar: NorthStarDriver | None = None
        self._status: dict[str, DeviceStatus] = {"robot": DeviceStatus(False, "connecting")}
        self._status["laser"] = DeviceStatus(False, "connecting", critical=False)
        if devices.northstar:
            self._status["northstar"] = DeviceStatus(False, "connecting", critical=False)
        #: Malformed answers dropped per device (the robot's; the drivers count their own).
        self.dropped: dict[str, int] = dict.fromkeys(self._status, 0)
        self._seen: set[str] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.battery_voltage: float | None = None

    # -- Source protocol -----------------------------------------------------------------
    def start(self, emit: Emit, clock: Clock) -> None:
        """Start the polling threads."""
        targets = [("robot", self._poll_robot), ("laser", self._read_laser)]
        if self.config.northstar:
            targets.append(("northstar", self._read_northstar))
        for name, target in targets:
            th = threading.Thread(target=target, args=(emit, clock), name=name, daemon=True)
            th.start()
            self._threads.append(th)

    def send_command(self, command: DriveCommand) -> None:
        """Hand the velocity to the client's keep-alive (never blocks on the network)."""
        self.robot.set_velocity(command.vx, command.vy, command.omega)

    def devices(self) -> dict[str, DeviceStatus]:
        """Each device's health."""
        with self._lock:
            return dict(self._status)

    @property
    def connected(self) -> bool:
        """True once every device has delivered data at least once."""
        with self._lock:
            return self._seen >= set(self._status)

    @property
    def finished(self) -> bool:
        """A live source never runs out of events."""
        return False

    def close(self) -> None:
        """Zero velocity first, then stop the threads and release the devices."""
        self.robot.stop()
        self._stop.set()
        deadline = time.monotonic() + JOIN_S  # one budget for all: each waits <= 0.5 s
        for th in self._threads:
            th.join(timeout=max(0.0, deadline - time.monotonic()))
        self.robot.close()
        for dev in (self._hokuyo, self._northstar):
            if dev is not None:
                dev.close()

    # -- threads -------------------------------------------------------------------------
    def _mark(self, device: str, ok: bool, detail: str, dropped: int | None = None) -> None:
        with self._lock:
            old = self._status[device]
            if dropped is not None:
                self.dropped[device] = dropped
            n = self.dropped[device]
            if n:
                detail = f"{detail} ({n} malformed dropped)"
            self._status[device] = DeviceStatus(ok, detail, old.critical, n)
            if ok:
                self._seen.add(device)

    def _poll_robot(self, emit: Emit, clock: Clock) -> None:
        next_power = 0.0
        backoff = self.config.poll_s
        malformed_run = failed_run = 0
        while not self._stop.is_set():
            start = time.monotonic()
            try:
                odo = self.robot.odometry()
                t = clock()
                emit(OdometryReading(t, odo.x, odo.y, odo.phi, odo.vx, odo.vy, odo.omega, odo.seq))
                emit(IrReading(clock(), tuple(self.robot.distances())))
                emit(BumperReading(clock(), self.robot.bumper()))
                if start >= next_power:
                    self.battery_voltage = self.robot.power().voltage
                    next_power = start + 2.0
                self._mark("robot", True, f"{self.config.robot_url} ok")
                backoff = self.config.poll_s
                malformed_run = failed_run = 0
            except RobotinoError as exc:
                if exc.cause.startswith(_MALFORMED_CAUSES):
                    malformed_run += 1
                    ok = malformed_run < MALFORMED_LIMIT and self._status["robot"].ok
                    detail = f"{self.config.robot_url}: dropped {exc.cause[:80]}"
                    self._mark("robot", ok, detail, self.dropped["robot"] + 1)
                else:
                    failed_run += 1
                    # one late answer under load is retried at once; two in a row: lost
                    lost = failed_run >= FAILURES_LIMIT or not self._status["robot"].ok
                    self._mark("robot", not lost, str(exc) if lost else f"retrying: {exc}")
                    backoff = min(2.0, backoff * 2) if lost else 0.0
            self._stop.wait(max(0.0, backoff - (time.monotonic() - start)))

    def _read_laser(self, emit: Emit, clock: Clock) -> None:
        if self.config.laser == "rest":
            self._poll_rest_laser(emit, clock)
        else:
            self._read_hokuyo(emit, clock)

    def _read_hokuyo(self, emit: Emit, clock: Clock) -> None:
        port = self.config.laser
        offset = time.monotonic() - clock()  # host monotonic -> session time
        while not self._stop.is_set() and self._hokuyo is None:
            try:
                driver = HokuyoDriver(port)
                driver.open()
                driver.start()
                self._hokuyo = driver
            except HokuyoError as exc:
                self._mark("laser", False, str(exc))
                self._stop.wait(1.0)
        while not self._stop.is_set():
            scan = self._hokuyo.get_scan(timeout_s=0.5)
            if scan is None:
                err = self._hokuyo.last_error
                self._mark("laser", False, f"{port}: no scan for 0.5 s ({err or 'waiting'})")
                continue
            emit(_hokuyo_event(scan, offset))
            stats = self._hokuyo.stats
            detail = f"{port}: {stats.scans} scans, {stats.reconnects} connects"
            self._mark("laser", True, detail, stats.bad_scans + stats.resyncs)

    def _poll_rest_laser(self, emit: Emit, clock: Clock) -> None:
        last_seq = None
        while not self._stop.is_set():
            try:
                scan = self.robot.scan0()
                t_rx = clock()
                if scan.seq != last_seq:
                    last_seq = scan.seq
                    emit(_rest_scan_event(scan, t_rx))
                self._mark("laser", True, f"{self.config.robot_url}/data/scan0 seq {scan.seq}")
            except RobotinoError as exc:
                if exc.cause.startswith(_MALFORMED_CAUSES):
                    ok = self._status["laser"].ok
                    detail = f"dropped {exc.cause[:80]}"
                    self._mark("laser", ok, detail, self.dropped["laser"] + 1)
                else:
                    self._mark("laser", False, str(exc))
            self._stop.wait(0.05)

    def _read_northstar(self, emit: Emit, clock: Clock) -> None:
        port = self.config.northstar
        assert port is not None
        offset = time.monotonic() - clock()
        while not self._stop.is_set() and self._northstar is None:
            try:
                ns = NorthStarDriver(
                    port, room=self.config.northstar_room, ceiling_m=self.config.ceiling_m
                )
                ns.start()
                self._northstar = ns
            except NorthStarError as exc:
                self._mark("northstar", False, str(exc))
                self._stop.wait(1.0)
        while not self._stop.is_set():
            try:
                pose = self._northstar.read(timeout_s=0.5)
            except NorthStarError as exc:
                self._mark("northstar", False, str(exc))
                continue
            emit(_northstar_event(pose, offset))
            bad = self._northstar.stats.bad_frames
            self._mark("northstar", True, f"{port}: {'fix' if pose.ok else 'no fix'}", bad)


def _hokuyo_event(scan: HokuyoScan, offset: float) -> LaserScan:
    """A Hokuyo scan as an event: the first beam was measured one sweep of its steps
    before the reply's last byte arrived."""
    dt = URG_SCAN_TIME_S / URG_STEPS_PER_TURN
    n = scan.ranges_m.size
    t_first = scan.host_time_s - offset - n * dt
    return LaserScan(t_first, scan.angles_rad, scan.ranges_m, dt, URG_SCAN_TIME_S)


def _rest_scan_event(scan: RestScan, t_rx: float) -> LaserScan:
    """A /data/scan0 scan as an event, its first beam one sweep before receipt."""
    n = scan.ranges.size
    angles = scan.angle_min + np.arange(n) * scan.angle_increment
    sweep = scan.time_increment * n if scan.time_increment > 0 else scan.scan_time
    return LaserScan(t_rx - sweep, angles, scan.ranges, scan.time_increment, scan.scan_time)


def _northstar_event(pose: NorthStarPose, offset: float) -> HeadingReading:
    return HeadingReading(
        pose.host_time_s - offset, pose.theta_rad, pose.x_m, pose.y_m, pose.spots_visible, pose.ok
    )
