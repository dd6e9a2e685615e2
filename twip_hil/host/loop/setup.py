"""The devices' set-up before the loop, and their safe stop after it."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from twip_hil.host.config import RunConfig
from twip_hil.host.drivers import (
    DeviceFault,
    EposLine,
    restore_frame_timeout,
    set_frame_timeout,
)
from twip_hil.host.loop.faults import Stopped
from twip_hil.host.loop.robot import HostRobot
from twip_hil.host.shutdown import DriveEnd, step_timeout_s, stop_drives
from twip_hil.host.wiring import check_node_ids
from twip_hil.record.messages import DRIVE_END, drive_end_message


def set_up(
    robot: HostRobot,
    config: RunConfig,
    recorder: Any,
    stopping: Callable[[], bool],
    frame_timeouts_ms: dict[EposLine, int],
    *,
    dry_run: bool,
) -> None:
    """Set up the IMU, each line's frame timeout, and the drives (not enabled), each step
    logged; ``Stopped`` on a stop request. Each frame timeout changed goes into
    ``frame_timeouts_ms`` at once, so that ``shut_down`` puts it back whatever fails later."""
    r, rec, d = robot, recorder, config.drives

    def check_stop() -> None:
        if stopping():
            raise Stopped

    check_stop()
    info = r.imu.setup()
    rec.event(
        "info",
        "state",
        f"imu: 3DM-GX1 firmware {info.firmware}, serial {info.serial_number}, gain scales "
        f"accel {info.gains.accel} gyro {info.gains.gyro} mag {info.gains.mag}, "
        f"{r.imu.mode} mode",
    )
    for line in r.exchange.lines:
        check_stop()
        old = set_frame_timeout(r.exchange, line, d.frame_timeout_ms, d.timeout_s)
        if old is not None:
            frame_timeouts_ms[line] = old
            rec.event(
                "info",
                "state",
                f"{line.role}: RS-232 frame timeout {old} -> {d.frame_timeout_ms} ms",
            )
    rec.event("info", "state", check_node_ids(r.exchange, r.left, r.right, config))
    for drive in (r.left, r.right):
        check_stop()
        found = drive.setup(r.exchange, enable=False)
        rec.event(
            "info",
            "state",
            f"{drive.role}: EPOS hardware 0x{found.hardware_version:04X} software "
            f"0x{found.software_version:04X}, statusword 0x{found.statusword:04X}"
            + (" (dry run: not enabled)" if dry_run else ", enabled once armed"),
        )


def shut_down(
    robot: HostRobot,
    config: RunConfig,
    recorder: Any,
    frame_timeouts_ms: dict[EposLine, int],
    *,
    dry_run: bool,
) -> list[DriveEnd]:
    """Zero and disable both drives, each on its own (``shutdown``); log how each ended;
    put back the frame timeouts on the lines whose drives answered; stop the IMU."""
    r, d, rec = robot, config.drives, recorder
    step_s = step_timeout_s(d.frame_timeout_ms)

    def sent(role: str, message: dict[str, Any]) -> None:
        rec.write(f"/drive/{role}/command", message)

    drives = (r.left, r.right)
    ends = stop_drives(
        r.exchange,
        drives,
        budget_s=d.shutdown_timeout_s,
        step_timeout_s=step_s,
        write=not dry_run,
        log=sent,
    )
    for end in ends:
        rec.event(
            "info" if end.disabled else "error",
            f"{DRIVE_END}{end.role}",
            drive_end_message(
                disabled=end.disabled,
                setpoint_mA=end.setpoint_mA,
                zeroed=end.zeroed,
                statusword=end.statusword,
                problem=end.problem,
            ),
        )
    for line, ms in frame_timeouts_ms.items():
        answered = all(e.disabled for e, dr in zip(ends, drives, strict=True) if dr.line is line)
        if line.lost is not None or not answered:
            continue
        try:
            restore_frame_timeout(r.exchange, line, ms, step_s)
        except DeviceFault as exc:
            rec.event("error", "warning", f"shutdown: {exc}")
    r.imu.close()
    return ends
