"""``rephoto bench faults`` on the real flight firmware (ArduCopter SITL): the link to it blacked out in flight
must end in the firmware's own RTL within FS_GCS_TIMEOUT + 1 s of the last ground-station heartbeat it
received, with nothing archived lost; a vehicle kill takes the firmware and its companion together.

Without the binary the module skips, with one line. Everything is the bench's own (the vehicle the mission's
``sim.autopilot`` starts, the TCP frame proxy, the monitor on SERIAL2 with the firmware's clock, the blackout,
the archive re-read, the judge) except the patrol: ``standin_patrol.py`` is the real patrol with the vision
left out, so a trial needs no map build. At ``--speedup 2`` (the firmware vehicle's cap) the 5 s blackout is
10 s of the firmware's time, FS_GCS_TIMEOUT 4 s of it.
"""

import sys
from dataclasses import replace
from pathlib import Path

import pytest

from rephoto.bench.faults import QUICK, judge
from rephoto.bench.faults.link import run_blackout
from rephoto.bench.faults.rig import Trial, cmdline, descendants, firmware_pids, trial_folder
from rephoto.errors import FirmwareError
from rephoto.sim import firmware

SPEEDUP = 2.0
FS_GCS_TIMEOUT_S = 4.0  # the bench's (FaultsConfig.gcs_failsafe_s), set on the firmware by the vehicle process
STANDIN = Path(__file__).with_name("standin_patrol.py")

try:
    firmware.resolve_binary()
except FirmwareError as _e:
    pytest.skip(f"ArduPilot SITL not available: {_e}", allow_module_level=True)


def _config():
    return replace(QUICK, autopilot="ardupilot", speedup=SPEEDUP, targets=("gauge_1",), patrol_timeout_s=150.0,
                   gcs_failsafe_s=FS_GCS_TIMEOUT_S, rephoto_cmd=(sys.executable, str(STANDIN)))


def _base(tmp_path: Path) -> Path:
    base = tmp_path / "base"
    (base / "data" / "sites").mkdir(parents=True)  # the stand-in patrol needs no map
    return base


def _spy_vehicles(trial: Trial) -> list:
    started = []
    start = trial.vehicle

    def vehicle(*args, **kwargs):
        proc, info = start(*args, **kwargs)
        started.append(proc)
        return proc, info

    trial.vehicle = vehicle
    return started


def test_link_loss_on_the_firmware_is_rtl_within_fs_gcs_timeout_plus_1s_and_loses_nothing(tmp_path):
    with trial_folder(_config(), _base(tmp_path), tmp_path / "work", "blackout", 0) as trial:
        vehicles = _spy_vehicles(trial)
        r = run_blackout(trial)
        fw = [p for v in vehicles for p in descendants(v.proc.pid) if "arducopter" in cmdline(p)]
    assert len(fw) == 1 and firmware_pids(fw) == []  # the trial's firmware ran, and is gone after it
    assert r["autopilot"] == "ardupilot" and r["firmware"].startswith("4.")  # AUTOPILOT_VERSION, per trial
    ll = r["link_loss"]
    assert ll["mode_seen"] == "RTL" and ll["clock"] == "the firmware's SYSTEM_TIME"
    assert ll["last_heartbeat_from"] == "the monitor (routed on by the firmware)"
    assert ll["fs_gcs_timeout_s"] == FS_GCS_TIMEOUT_S and ll["fs_gcs_timeout_from"] == "the firmware (PARAM_VALUE)"
    latency = ll["mode_after_last_heartbeat_s"]
    assert FS_GCS_TIMEOUT_S - 0.2 <= latency <= FS_GCS_TIMEOUT_S + 1.0, ll  # never before its timeout either
    assert ll["mode_after_last_heartbeat_wall_s"] == pytest.approx(latency / SPEEDUP, rel=0.3)  # its clock ran 2×
    assert r["injected"]["proxy"]["up"]["blacked_out"] > 0 and r["injected"]["proxy"]["down"]["blacked_out"] > 0
    assert r["statuses"] == {"gauge_1": "failed"}  # the RTL took the vehicle from the patrol's flight
    assert r["archive"]["entries"] == 1 and r["archived_lost"] == 0 and not r["archive"]["problems"]
    assert r["patrols"][0]["rc"] in (0, 1) and not r["patrols"][0]["traceback"]  # it ended by itself
    row = judge("blackout", [r])
    assert row["met"] is True and row["flown_by"].startswith("ArduCopter 4.")


def test_a_vehicle_kill_takes_the_firmware_and_its_companion_and_leaves_no_process(tmp_path):
    trial = Trial(_config(), _base(tmp_path), tmp_path / "trial", seed=1)
    try:
        trial.prepare()
        proc, _info = trial.vehicle()
        fw = [p for p in descendants(proc.proc.pid) if "arducopter" in cmdline(p)]
        assert len(fw) == 1 and firmware_pids(fw) == fw  # pgrep -f arducopter lists it while it runs
        got = trial.kill_vehicle(proc)
    finally:
        trial.close()
    assert sorted(int(p) for p in got["killed_pids"]) == sorted([proc.proc.pid, *fw])
    assert got["orphans_alive"] == [] and got["firmware_pids_left"] == [] and firmware_pids(fw) == []
