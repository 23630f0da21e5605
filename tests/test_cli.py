"""The command line: real subprocesses, real exit codes, one-line errors without tracebacks."""

import json
import subprocess
import sys

import numpy as np
import pytest

from rephoto.sim.serve import ServeConfig, vehicle_process
from rephoto.sim.vehicle import VehicleConfig


def rephoto(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rephoto.cli", *args], capture_output=True, text=True, timeout=timeout
    )


def assert_one_line_error(out: subprocess.CompletedProcess, *needles: str) -> None:
    assert out.returncode == 2, out.stderr
    lines = [line for line in out.stderr.splitlines() if line.startswith("rephoto: error:")]
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    for n in needles:
        assert n in lines[0], lines[0]


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["sim", "snapshot", "--site", "moon", "--pose", "0,0,-1,0,0", "--out", "x.png"], ["unknown site 'moon'"]),
        (["sim", "snapshot", "--site", "yard", "--lighting", "eclipse", "--pose", "0,0,-1,0,0", "--out", "x.png"],
         ["eclipse"]),
        (["sim", "snapshot", "--site", "yard", "--pose", "0,0,-1", "--out", "x.png"], ["--pose", "5"]),
        (["sim", "snapshot", "--site", "yard", "--pose", "0,0,-1,0,0", "--out", "x.png", "--changes", "melt:wall"],
         ["melt:wall"]),
        (["sim", "serve", "--site", "moon"], ["moon"]),
        (["drone", "status", "--url", "udpout:127.0.0.1:9", "--timeout", "1"], ["udpout:127.0.0.1:9"]),
        (["log", "summary", "no_such.mcap"], ["no_such.mcap"]),
        (["bench", "align", "--keyflow-radius", "0", "--out", "x"], ["--keyflow-radius", "> 0"]),
    ],
)
def test_bad_input_gets_one_line_and_exit_2(args, needles):
    assert_one_line_error(rephoto(*args), *needles)


def test_snapshot_writes_png_and_metric_depth(tmp_path):
    import cv2

    out = rephoto("sim", "snapshot", "--site", "yard", "--lighting", "dusk", "--pose", "0,0,-2,0,0",
                  "--width", "160", "--height", "120", "--out", str(tmp_path / "f.png"))
    assert out.returncode == 0, out.stderr
    img = cv2.imread(str(tmp_path / "f.png"))
    depth = np.load(tmp_path / "f.depth.npy")
    assert img.shape == (120, 160, 3) and depth.shape == (120, 160) and depth.dtype == np.float32
    finite = depth[np.isfinite(depth)]
    assert finite.size > 0 and 0.1 < np.median(finite) < 100


@pytest.mark.slow
@pytest.mark.alone
def test_drone_commands_against_a_running_vehicle():
    # each command is a ground station of its own: the link-loss failsafe (30 simulated s here, 15 s of wall
    # time) must outlast the gap between two of them, each a fresh interpreter, on a loaded machine
    cfg = ServeConfig(site="yard", lighting="noon", mavlink="udpin:127.0.0.1:0", camera=False, speedup=2.0,
                      vehicle=VehicleConfig(gcs_failsafe_timeout_s=30.0))
    with vehicle_process(cfg, timeout_s=120) as (_proc, info):
        url = ["--url", info.connect]
        status = rephoto("drone", "status", *url)
        assert status.returncode == 0, status.stderr
        tel = json.loads(status.stdout)
        assert tel["armed"] is False and tel["mode"]
        up = rephoto("drone", "takeoff", *url, "--alt", "2")
        assert up.returncode == 0 and "airborne" in up.stdout, up.stderr
        assert "will fire 30 s after this command exits" in up.stderr, "the note reads the vehicle's FS_GCS_TIMEOUT"
        move = rephoto("drone", "move", *url, "--offset", "1,0,0")
        assert move.returncode == 0, move.stderr
        land = rephoto("drone", "land", *url)
        assert land.returncode == 0, land.stderr


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["mission", "schema", "--out", "/nonexistent/dir/x.json"], ["/nonexistent/dir/x.json"]),
        (["sim", "pairs", "--out", "/tmp/x", "--size", "nanxnan"], ["--size", "finite"]),
    ],
)
def test_bad_paths_and_numbers_get_one_line_too(args, needles):
    assert_one_line_error(rephoto(*args), *needles)


def test_bad_takeoff_altitude_is_refused_before_connecting():
    out = rephoto("drone", "takeoff", "--url", "udpout:127.0.0.1:9", "--alt", "-1", "--timeout", "1")
    assert out.returncode == 2 and "--alt" in out.stderr and "Traceback" not in out.stderr
