"""`mars mocap-bridge`: one rigid body of a real motion-capture system (Vicon, OptiTrack,
Qualisys, VRPN, or the library's mock) to the leader's motion-capture ports, as signed, pose-only
``ODOMETRY`` from system id 200 (what the simulator sends), through the ``motioncapture``
library (one interface over the vendors' SDKs).

Frames: the systems report z up (x forward, y left); the stack flies NED/FRD, so a point
``(x, y, z)`` becomes ``(x, -y, -z)`` and an attitude is turned by half a turn about x.
Time: each pose is stamped with this computer's monotonic clock when the frame arrived (the
library gives no capture time); the leader maps it with the nominal latency.
"""

from __future__ import annotations

import contextlib
import math
import socket
import time
from dataclasses import dataclass

import numpy as np

from flightstack.wire.protocol import MOCAP_SYSTEM_ID, mavlink, new_encoder, pack

SYSTEMS = ("mock", "vicon", "optitrack", "optitrack_closed_source", "qualisys", "vrpn",
           "motionanalysis", "nokov", "fzmotion")


def flu_to_ned(position: np.ndarray, q_wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A z-up pose to NED/FRD: ``diag(1, -1, -1)`` on both sides of the rotation."""
    p = np.asarray(position, dtype=float)
    w, x, y, z = (float(v) for v in q_wxyz)
    return np.array([p[0], -p[1], -p[2]]), np.array([w, x, -y, -z])


def odometry(t_us: int, position_ned: np.ndarray, q_ned: np.ndarray
             ) -> mavlink.MAVLink_odometry_message:
    """Pose-only ODOMETRY (velocities NaN), as the simulator's motion-capture model sends."""
    nan3 = [math.nan] * 3
    nan21 = [math.nan] + [0.0] * 20
    return mavlink.MAVLink_odometry_message(
        t_us, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
        *position_ned.tolist(), q_ned.tolist(), *nan3, *nan3, nan21, nan21, 0,
        mavlink.MAV_ESTIMATOR_TYPE_MOCAP, 100)


@dataclass(frozen=True)
class BridgeOptions:
    system: str
    body: str  # the rigid body's name in the motion-capture system
    key: bytes
    host: str = ""  # the motion-capture server (or, for "mock", unused)
    peers: tuple[tuple[str, int], ...] = (("127.0.0.1", 14530),)
    mock_bodies: str = ""  # "mock": name(x,y,z,qw,qx,qy,qz) of the bodies it reports
    duration_s: float | None = None


def connect(opts: BridgeOptions):
    import motioncapture

    if opts.system not in SYSTEMS:
        raise ValueError(f"--system: one of {', '.join(SYSTEMS)}, got {opts.system!r}")
    cfg = {"rigid_bodies": opts.mock_bodies, "rate": "120"} if opts.system == "mock" else \
        {"hostname": opts.host}
    try:
        return motioncapture.connect(opts.system, cfg)
    except RuntimeError as exc:
        raise ConnectionError(f"{opts.system} at {opts.host or '-'}: {exc}") from exc


def run_bridge(opts: BridgeOptions) -> dict[str, int]:
    """Forward frames until ``duration_s`` (or interrupted); counts of what happened."""
    mc = connect(opts)
    mav = new_encoder(MOCAP_SYSTEM_ID, mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY, opts.key)
    counts = {"frames": 0, "sent": 0, "missing_body": 0, "not_finite": 0}
    t_end = None if opts.duration_s is None else time.monotonic() + opts.duration_s
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        while t_end is None or time.monotonic() < t_end:
            mc.waitForNextFrame()
            t_us = int(time.monotonic() * 1e6)
            counts["frames"] += 1
            body = mc.rigidBodies.get(opts.body)
            if body is None:
                counts["missing_body"] += 1
                continue
            r = body.rotation
            p, q = flu_to_ned(np.asarray(body.position), np.array([r.w, r.x, r.y, r.z]))
            if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
                counts["not_finite"] += 1  # the system lost the body (occlusion)
                continue
            frame = pack(mav, odometry(t_us, p, q))
            for peer in opts.peers:
                with contextlib.suppress(OSError):
                    sock.sendto(frame, peer)
            counts["sent"] += 1
    return counts
