"""The UDP ports of one flight, derived from one base port (PX4 SITL's 14540 by default).

=====================  =====================  =======================================
who listens            port                   traffic
=====================  =====================  =======================================
follower i (vehicle)   base + i               simulator / PX4 unit i -> its follower
simulator unit i       base + 40 + i          follower i -> its vehicle (PX4 SITL: 14580+i)
leader (mocap)         base - 10              simulator -> leader: assembly ODOMETRY
leader (followers)     base - 20              followers -> leader: heartbeats, unit telemetry
standby (mocap)        base - 11              simulator -> standby leader: assembly ODOMETRY
standby (followers)    base - 21              followers, primary -> standby: the same, plus
                                              the primary's controller state
follower i (leader)    base + 100 + i         leader -> follower i: motor commands
ground station         14550, or --gcs PORT   simulated unit i's ground-station link
                                              (from a port of its own) -> QGroundControl
=====================  =====================  =======================================
"""

from __future__ import annotations

from dataclasses import dataclass

MAX_UNITS = 40
GCS_PORT = 14550  # where QGroundControl listens for vehicles


@dataclass(frozen=True)
class PortPlan:
    base: int = 14540
    host: str = "127.0.0.1"

    def vehicle(self, i: int) -> int:
        return self.base + i

    def sim_unit(self, i: int) -> int:
        return self.base + MAX_UNITS + i

    @property
    def mocap(self) -> int:
        return self.base - 10

    @property
    def leader(self) -> int:
        return self.base - 20

    @property
    def standby_mocap(self) -> int:
        return self.base - 11

    @property
    def standby_leader(self) -> int:
        return self.base - 21

    def follower(self, i: int) -> int:
        return self.base + 100 + i

    def check(self, n_units: int) -> None:
        if n_units > MAX_UNITS:
            raise ValueError(f"at most {MAX_UNITS} units per port plan, got {n_units}")
        if not (self.base - 21 >= 1024 and self.base + 100 + n_units <= 65535):
            raise ValueError(f"base port {self.base} leaves the range 1024..65535")
