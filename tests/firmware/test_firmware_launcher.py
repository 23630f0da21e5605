"""The SITL launcher's checks (rephoto.sim.firmware): a bad binary is one typed line, here or without the
firmware; the shipped one is ArduCopter SITL."""

import os
import stat
import subprocess
import sys
import time

import pytest

from rephoto.errors import FirmwareError, RephotoError
from rephoto.sim import firmware
from rephoto.sim.firmware import Firmware, FirmwareConfig


def test_a_bad_sitl_path_is_one_typed_line(tmp_path, monkeypatch):
    cases = {}
    with pytest.raises(FirmwareError) as e:
        firmware.check_binary(tmp_path / "nope")
    cases["missing"] = str(e.value)
    assert "not found" in cases["missing"] and "--sitl" in cases["missing"]
    plain = tmp_path / "plain"
    plain.write_text("#!/bin/sh\necho hi\n")
    with pytest.raises(FirmwareError, match="not an executable"):
        firmware.check_binary(plain)
    plain.chmod(plain.stat().st_mode | stat.S_IXUSR)
    with pytest.raises(FirmwareError, match="not ArduCopter"):
        firmware.check_binary(plain)
    monkeypatch.setenv(firmware.ENV_SITL, str(tmp_path / "from-env"))
    with pytest.raises(FirmwareError, match=r"\$REPHOTO_ARDUPILOT_SITL") as e:
        Firmware.start(FirmwareConfig())
    cases["env"] = str(e.value)
    for text in cases.values():
        assert "\n" not in text
    with pytest.raises(RephotoError, match="instance"):
        FirmwareConfig(instance=-1)
    with pytest.raises(RephotoError, match="params"):
        FirmwareConfig(params={"bad name": 1})


def test_the_binary_is_arducopter_sitl():
    try:
        path, version = firmware.check_binary()
    except FirmwareError as e:
        pytest.skip(f"ArduPilot SITL not available: {e}")
    assert version.startswith("ArduCopter V4.") and os.access(path, os.X_OK)


def test_the_vehicle_process_refuses_a_bad_path_or_option_with_one_line_and_exit_2(tmp_path):
    for argv, why in ((["--sitl", str(tmp_path / "nope")], "not found"), (["--param", "FS_GCS_ENABLE"], "NAME=NUMBER"),
                      (["--home", "47.1,8.5"], "LAT,LON,ALT")):
        out = subprocess.run([sys.executable, "-m", "rephoto.sim.firmware", *argv], capture_output=True, text=True,
                             timeout=60, check=False)
        assert out.returncode == 2, out.stderr
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("rephoto: error: ") and why in lines[0], out.stderr


_CRASHING_STARTER = """
import os, signal, sys
from rephoto.sim.firmware import Firmware, FirmwareConfig, free_instance
fw = Firmware.start(FirmwareConfig(instance=free_instance(), udp_port=0, die_with_parent=True))
print(fw.proc.pid, flush=True)
os.kill(os.getpid(), signal.SIGABRT)  # a native crash of the vehicle process: no cleanup runs
"""


def test_a_vehicle_process_that_crashes_takes_its_firmware_with_it():
    try:
        firmware.check_binary()
    except FirmwareError as e:
        pytest.skip(f"ArduPilot SITL not available: {e}")
    out = subprocess.run([sys.executable, "-c", _CRASHING_STARTER], capture_output=True, text=True, timeout=60,
                         check=False)
    assert out.returncode == -6, out.stderr
    pid = int(out.stdout.split()[0])
    for _ in range(50):  # the kernel's SIGKILL is at once; reaping by init can take a moment
        if not _alive(pid):
            break
        time.sleep(0.1)
    assert not _alive(pid), f"firmware {pid} outlived the process that started it"


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False
