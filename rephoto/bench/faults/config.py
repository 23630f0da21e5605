"""The bench's settings (light: ``rephoto bench faults --help`` imports only this)."""

from __future__ import annotations

from dataclasses import dataclass, replace

from rephoto.errors import ConfigError, check_fields

AUTOPILOTS = ("rephoto", "ardupilot")


@dataclass(frozen=True, kw_only=True)
class FaultsConfig:
    """The bench's settings. ``trials`` per fault (``loss10`` gets ``loss10_trials``)."""

    faults: tuple[str, ...] = ()  # empty: every fault
    site: str = "indoor"
    targets: tuple[str, ...] = ("gauge_1", "valve_1", "gauge_2")
    target_lighting: str = "noon"
    lighting: str = "dusk"
    changes: tuple[str, ...] = ("damage:wall_east_lower_1:graffiti",)
    link_loss_action: str = "RTL"
    gcs_failsafe_s: float = 4.0  # the vehicle's FS_GCS_TIMEOUT: under the 5 s blackout, over 3 lost heartbeats
    trials: int = 1
    loss10_trials: int = 7  # × len(targets) targets at 10 % loss
    kills: int = 10
    kill_window_s: tuple[float, float] = (5.0, 120.0)  # a patrol of 3 targets takes ~100 s here
    blackout_s: float = 5.0
    patrol_timeout_s: float = 900.0
    # faults that patrol only the first target (the rest need several: a kill between targets, a disk
    # full after the first entry, a worker death seen by the next target)
    single_target_faults: tuple[str, ...] = ()
    seed: int = 0
    # who flies the trials' vehicle: "rephoto" (our vehicle emulation) or "ardupilot" (ArduCopter SITL at
    # ``sitl``, None: $REPHOTO_ARDUPILOT_SITL, else ../shared/tools/ardupilot), as the mission's sim.autopilot;
    # ``speedup`` is its sim.speedup (the firmware flies at most rephoto.sim.firmware_vehicle.MAX_SPEEDUP)
    autopilot: str = "rephoto"
    sitl: str | None = None
    speedup: float = 1.0
    # the ``rephoto`` command the trials run (empty: this interpreter's ``python -m rephoto.cli``); a test
    # puts a stand-in patrol here
    rephoto_cmd: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        lo, hi = self.kill_window_s
        if not self.targets or self.trials < 1 or self.loss10_trials < 1 or self.kills < 0 or not 0 <= lo <= hi:
            raise ConfigError("FaultsConfig: targets, trials ≥ 1, kills ≥ 0 and a kill window 0 ≤ lo ≤ hi")
        if self.gcs_failsafe_s <= 0 or self.blackout_s <= 0 or self.patrol_timeout_s <= 0:
            raise ConfigError("FaultsConfig: gcs_failsafe_s, blackout_s and patrol_timeout_s must be > 0")
        if self.autopilot not in AUTOPILOTS:
            raise ConfigError(f"--autopilot: {' or '.join(AUTOPILOTS)}, got {self.autopilot!r}")
        if not 0 < self.speedup <= 100:
            raise ConfigError(f"--speedup: in (0, 100], got {self.speedup:g}")
        check_fields(self, {"link_loss_action": self.link_loss_action in ("RTL", "LAND", "HOLD")})

    def for_fault(self, fault: str) -> FaultsConfig:
        return replace(self, targets=self.targets[:1]) if fault in self.single_target_faults else self


QUICK = FaultsConfig(targets=("gauge_1", "valve_1"), loss10_trials=1, kills=10, kill_window_s=(5.0, 60.0),
                     patrol_timeout_s=480.0,
                     single_target_faults=("loss10", "loss30", "delay200", "dup_reorder", "blackout", "camera_stall",
                                           "camera_corrupt", "vehicle_kill"))


__all__ = ["AUTOPILOTS", "QUICK", "FaultsConfig"]
