"""The real flight firmware: ArduPilot Copter SITL (``arducopter``) as a child process.

``Firmware.start(FirmwareConfig(speedup=5))`` checks the binary, writes the extra defaults file into a run
folder (the firmware writes ``eeprom.bin`` and ``logs/`` there), starts it and waits, bounded, until it
listens on its TCP port; ``firmware.url`` (``tcp:127.0.0.1:5760+10·I``) is what ``Drone.connect`` takes. The
simulation does not start until a client connects there. ``--serial1`` also sends MAVLink to a UDP port
(``firmware.udp_url`` is the ``udpin:`` end a second client listens on). ``stop()`` ends it (SIGTERM, then
SIGKILL, bounded). The firmware exits by itself when its parent process ends: hold it from a process that lives
for the whole run. ``python -m rephoto.sim.firmware --sitl PATH -I N --sysid S --speedup X`` is such a process: it
prints a READY line in the format of ``rephoto sim serve`` (``mavlink=`` and ``connect=`` the TCP URL) and runs
until SIGTERM / SIGINT.

The binary: an explicit path, else ``$REPHOTO_ARDUPILOT_SITL``, else ``<repo>/../shared/tools/ardupilot/
arducopter``. A missing, non-executable or non-ArduCopter file is a :class:`~rephoto.errors.FirmwareError` with
one line.

Physics: ``--model +`` is the firmware's own quadcopter. A flight-conditions preset (:mod:`rephoto.sim.
conditions`) reaches it through :mod:`rephoto.sim.firmware_vehicle` and :mod:`rephoto.sim.companion`:

- wind: ``WindConfig.speed_mps`` -> ``SIM_WIND_SPD`` (m/s), ``from_deg`` -> ``SIM_WIND_DIR`` (degrees, the
  direction it blows from), ``gust_mps`` -> ``SIM_WIND_TURB`` (m/s), indoors none;
- position estimate: outdoors the preset's GNSS wander is the offset of the firmware's simulated GNSS
  (``SIM_GPS1_GLTCH_*``, set by the companion); indoors there is no GNSS (``GPS1_TYPE`` 0) and the EKF
  navigates from the companion's visual odometry (``VISO_TYPE`` 1, ``EK3_SRC1_POSXY`` 6);
- the camera effects belong to the camera component, not the firmware.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import mmap
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from rephoto.errors import ConfigError, FirmwareError, LinkTimeout, RephotoError, check_fields
from rephoto.sitl import DEFAULT_SITL, ENV_SITL

logger = logging.getLogger(__name__)

TCP_BASE_PORT = 5760  # SERIAL0; -I N adds 10·N
UDP_BASE_PORT = 14550  # where --serial1 sends by default here; + 10·N
_PARAM_NAME = re.compile(r"^[A-Z][A-Z0-9_]{0,15}$")
_VERSION = re.compile(rb"ArduCopter V\d+\.\d+\.\d+[-\w]*")
# Options the SITL build's own option parser prints for --help (AP_HAL_SITL's SITL_cmdline).
_HELP_MARKS = ("--speedup", "--instance", "--defaults", "--model", "--home")


@dataclass(frozen=True, kw_only=True)
class FirmwareConfig:
    """One SITL vehicle. ``params`` (name -> value) are written to an extra defaults file read after
    ``defaults`` (None: ``copter.parm`` beside the binary), e.g. ``{"FS_GCS_ENABLE": 1, "SIM_WIND_SPD": 3}``."""

    binary: str | None = None  # None: $REPHOTO_ARDUPILOT_SITL, else DEFAULT_SITL
    instance: int = 0  # -I: every port + 10·instance
    sysid: int = 1  # MAV_SYSID
    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594
    home_alt_m: float = 488.0  # above mean sea level
    home_yaw: float = 0.0  # radians, clockwise from north
    speedup: float = 1.0  # simulated seconds per wall second
    model: str = "+"  # the firmware's own quadcopter physics
    defaults: str | None = None
    params: Mapping[str, float] = field(default_factory=dict)
    udp_port: int | None = None  # --serial1 udpclient target; None: 14550 + 10·instance; 0: no UDP output
    run_dir: str | None = None  # None: a fresh temporary folder, removed by stop()
    wipe: bool = True  # start from a fresh eeprom (parameters from the defaults files only)
    start_timeout_s: float = 20.0  # wall seconds for the TCP port to listen
    # SIGKILL the firmware when the thread that started it ends (``setpriv --pdeathsig``), so a vehicle
    # process that crashes leaves no firmware behind; only for a starter that lives as long as its process
    die_with_parent: bool = False

    def __post_init__(self) -> None:
        check_fields(self, {"instance": isinstance(self.instance, int) and 0 <= self.instance <= 50},
                     "must be an integer 0–50")
        check_fields(self, {"sysid": isinstance(self.sysid, int) and 1 <= self.sysid <= 254},
                     "must be an integer 1–254")
        check_fields(self, {"home_lat_deg": -90.0 <= self.home_lat_deg <= 90.0,
                            "home_lon_deg": -180.0 <= self.home_lon_deg <= 180.0}, "is out of range")
        check_fields(self, {name: math.isfinite(getattr(self, name)) for name in ("home_alt_m", "home_yaw")},
                     "must be finite")
        check_fields(self, {"speedup": math.isfinite(self.speedup) and 0 < self.speedup <= 100}, "must be in (0, 100]")
        check_fields(self, {"start_timeout_s": math.isfinite(self.start_timeout_s) and self.start_timeout_s > 0},
                     "must be positive")
        udp_ok = self.udp_port is None or (isinstance(self.udp_port, int) and 0 <= self.udp_port <= 65535)
        check_fields(self, {"udp_port": udp_ok}, "must be a port number")
        check_fields(self, {"model": bool(self.model) and not any(c.isspace() for c in self.model)},
                     "must be one word (e.g. '+')")
        for name, value in self.params.items():
            if not isinstance(name, str) or not _PARAM_NAME.match(name):
                raise ConfigError(f"FirmwareConfig.params: {name!r} is not an ArduPilot parameter name "
                                  "(1–16 of A–Z, 0–9, _)")
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ConfigError(f"FirmwareConfig.params: {name} must be a finite number, got {value!r}")

    @property
    def tcp_port(self) -> int:
        return TCP_BASE_PORT + 10 * self.instance

    @property
    def udp_out_port(self) -> int | None:
        port = UDP_BASE_PORT + 10 * self.instance if self.udp_port is None else self.udp_port
        return port or None


def resolve_binary(path: str | os.PathLike[str] | None = None) -> Path:
    """The SITL binary to run: ``path``, else ``$REPHOTO_ARDUPILOT_SITL``, else :data:`DEFAULT_SITL`.
    FirmwareError when it is missing or not executable (it is not run here: see :func:`check_binary`)."""
    if path is not None and str(path):
        p, origin = Path(path), "the given path"
    elif os.environ.get(ENV_SITL):
        p, origin = Path(os.environ[ENV_SITL]), f"${ENV_SITL}"
    else:
        p, origin = DEFAULT_SITL, "the default path"
    if not p.exists():
        raise FirmwareError(f"ArduPilot SITL binary not found at {p} ({origin}); pass --sitl PATH or set {ENV_SITL}")
    if not p.is_file() or not os.access(p, os.X_OK):
        raise FirmwareError(f"ArduPilot SITL binary {p} is not an executable file")
    return p.resolve()


def _version_in(path: Path) -> str | None:
    """The ``ArduCopter Vx.y.z`` banner compiled into the binary, or None."""
    try:
        with path.open("rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
            found = _VERSION.search(m)
            return found.group(0).decode("ascii", "replace") if found else None
    except (OSError, ValueError):
        return None


def check_binary(path: str | os.PathLike[str] | None = None, timeout_s: float = 5.0) -> tuple[Path, str]:
    """(resolved path, version banner) of an ArduCopter SITL build; FirmwareError when it is missing, not
    executable, not ArduCopter (no ``ArduCopter V`` banner), or not a SITL build (its ``--help``, run with a
    ``timeout_s`` bound in an empty folder, lacks the SITL options)."""
    p = resolve_binary(path)
    version = _version_in(p)
    if version is None:
        raise FirmwareError(f"{p} is not ArduCopter: no 'ArduCopter V' banner in the binary")
    with tempfile.TemporaryDirectory(prefix="rephoto-sitl-check-") as tmp:
        try:
            out = subprocess.run([str(p), "--help"], cwd=tmp, stdin=subprocess.DEVNULL, capture_output=True,
                                 timeout=timeout_s, check=False)
        except subprocess.TimeoutExpired as e:
            raise FirmwareError(f"{p} --help did not finish within {timeout_s:g} s: not an ArduPilot SITL build") from e
        except OSError as e:
            raise FirmwareError(f"{p} cannot be run: {e}") from e
    text = (out.stdout + out.stderr).decode("utf-8", "replace")
    missing = [m for m in _HELP_MARKS if m not in text]
    if missing:
        raise FirmwareError(f"{p} is {version} but not a SITL build: its --help lacks {', '.join(missing)}")
    return p, version


def _listening(port: int) -> bool | None:
    """Whether some socket LISTENs on TCP ``port`` (from /proc/net/tcp{,6}); None where /proc does not say.
    Reading it does not connect, so the firmware's simulation does not start."""
    found = None
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        found = bool(found)
        for line in lines:
            cols = line.split()
            if len(cols) > 3 and cols[3] == "0A" and int(cols[1].rsplit(":", 1)[1], 16) == port:
                return True
    return found


def free_instance(first: int = 0, last: int = 50) -> int:
    """The first ``-I`` instance from ``first`` whose TCP ports (SERIAL0–2: 5760, 5762, 5763 + 10·I) nobody
    listens on now (a moment later another process may take them). FirmwareError when none is free."""
    for instance in range(first, last + 1):
        base = TCP_BASE_PORT + 10 * instance
        if not any(_listening(port) for port in (base, base + 2, base + 3)):
            return instance
    raise FirmwareError(f"no free SITL instance in {first}–{last}: every one's TCP port is in use")


def _write_params(path: Path, params: Mapping[str, float]) -> None:
    lines = [f"{name} {float(v):.9g}" for name, v in sorted(params.items())]
    path.write_text("# written by rephoto.sim.firmware: read after the defaults file\n" + "\n".join(lines) + "\n")


class Firmware:
    """A running ``arducopter`` SITL. Use :meth:`start` (or :func:`running_firmware`); end with :meth:`stop`."""

    def __init__(self, config: FirmwareConfig, binary: Path, version: str, run_dir: Path, own_dir: bool,
                 proc: subprocess.Popen[bytes]) -> None:
        self.config = config
        self.binary = binary
        self.version = version
        self.run_dir = run_dir
        self._own_dir = own_dir
        self.proc = proc

    @property
    def url(self) -> str:
        """The ground station's URL: SERIAL0, ``tcp:127.0.0.1:5760+10·I``."""
        return f"tcp:127.0.0.1:{self.config.tcp_port}"

    @property
    def udp_url(self) -> str | None:
        """The ``udpin:`` end of ``--serial1`` (a second client binds it), or None without UDP output."""
        port = self.config.udp_out_port
        return None if port is None else f"udpin:127.0.0.1:{port}"

    @property
    def log_path(self) -> Path:
        return self.run_dir / "arducopter.log"

    def log_tail(self, lines: int = 5) -> str:
        """The last ``lines`` lines of the firmware's own output, joined by `` | `` (for one-line errors)."""
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return " | ".join(line.strip() for line in text.splitlines()[-lines:] if line.strip())

    @classmethod
    def start(cls, config: FirmwareConfig | None = None) -> Firmware:
        """Check the binary, write the defaults, start the firmware and wait (bounded) until its TCP port
        listens. FirmwareError for a bad binary, a port already taken or a firmware that exits; LinkTimeout
        when it does not listen within ``config.start_timeout_s``."""
        config = config or FirmwareConfig()
        binary, version = check_binary(config.binary)
        defaults = Path(config.defaults) if config.defaults else binary.parent / "copter.parm"
        if not defaults.is_file():
            raise FirmwareError(f"defaults file {defaults} not found")
        if _listening(config.tcp_port):
            raise FirmwareError(f"TCP port {config.tcp_port} is already in use: another firmware with -I "
                                f"{config.instance}? Pick another instance")
        own_dir = config.run_dir is None
        run_dir = Path(tempfile.mkdtemp(prefix="rephoto-sitl-")) if own_dir else Path(str(config.run_dir))
        try:
            run_dir.mkdir(parents=True, exist_ok=True)
            files = [str(defaults.resolve())]
            if config.params:
                extra = run_dir / "rephoto-extra.parm"
                _write_params(extra, config.params)
                files.append(str(extra))
            home = (f"{config.home_lat_deg:.7f},{config.home_lon_deg:.7f},{config.home_alt_m:.2f},"
                    f"{math.degrees(config.home_yaw) % 360.0:.1f}")
            argv = [str(binary), "--model", config.model, "--speedup", f"{config.speedup:g}",
                    "--defaults", ",".join(files), "-I", str(config.instance), "--sysid", str(config.sysid),
                    "--home", home]
            if config.wipe:
                argv.append("--wipe")
            if config.udp_out_port is not None:
                argv.append(f"--serial1=udpclient:127.0.0.1:{config.udp_out_port}")
            if config.die_with_parent and shutil.which("setpriv"):
                argv = ["setpriv", "--pdeathsig", "KILL", "--", *argv]
            logger.info("starting %s: %s (in %s)", version, " ".join(argv), run_dir)
            with (run_dir / "arducopter.log").open("wb") as log:
                proc = subprocess.Popen(argv, cwd=run_dir, stdin=subprocess.DEVNULL, stdout=log,
                                        stderr=subprocess.STDOUT, start_new_session=False)
        except OSError as e:
            if own_dir:
                shutil.rmtree(run_dir, ignore_errors=True)
            raise FirmwareError(f"cannot start {binary}: {e}") from e
        fw = cls(config, binary, version, run_dir, own_dir, proc)
        try:
            fw._wait_listening(config.start_timeout_s)
        except BaseException:
            fw.stop()
            raise
        return fw

    def _wait_listening(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        port = self.config.tcp_port
        while True:
            code = self.proc.poll()
            if code is not None:
                raise FirmwareError(f"{self.version} exited ({code}) before listening on TCP {port}: "
                                    f"{self.log_tail() or 'no output'}")
            up = _listening(port)
            if up is None:  # no /proc to read: a connection probe (it starts the simulation early)
                with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=0.5):
                    up = True
            if up:
                logger.info("%s listens on %s (pid %d)", self.version, self.url, self.proc.pid)
                return
            if time.monotonic() >= deadline:
                raise LinkTimeout(f"{self.version} did not listen on TCP {port} within {timeout_s:g} s: "
                                  f"{self.log_tail() or 'no output'}")
            time.sleep(0.05)

    @property
    def running(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 5.0) -> int:
        """SIGTERM, then SIGKILL after ``timeout_s``; removes a temporary run folder. Returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                logger.warning("%s (pid %d) ignored SIGTERM: killing it", self.version, self.proc.pid)
                self.proc.kill()
                self.proc.wait(timeout_s)
        if self._own_dir:
            shutil.rmtree(self.run_dir, ignore_errors=True)
        return int(self.proc.returncode)

    def __enter__(self) -> Firmware:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


# ---- the vehicle process: `python -m rephoto.sim.firmware` (what `rephoto sim serve --autopilot ardupilot` runs) --


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The firmware's options, for ``rephoto sim serve --autopilot ardupilot`` and ``python -m`` here."""
    p.add_argument("--sitl", default=None, metavar="PATH",
                   help=f"the arducopter SITL binary (default: ${ENV_SITL}, else {DEFAULT_SITL})")
    p.add_argument("-I", "--instance", type=int, default=0, help="SITL instance: every port + 10·N")
    p.add_argument("--sysid", type=int, default=1, help="the vehicle's MAVLink system id")
    p.add_argument("--speedup", type=float, default=1.0, help="simulated seconds per wall second")
    p.add_argument("--home", default=None, metavar="LAT,LON,ALT,YAW_DEG", help="start location (degrees, m AMSL)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="an extra default parameter (repeatable), e.g. FS_GCS_ENABLE=1 or SIM_WIND_SPD=3")
    p.add_argument("--udp-port", type=int, default=None, help="--serial1 UDP output port (0: none)")
    p.add_argument("--run-dir", default=None, help="where it writes eeprom.bin and logs (default: a temp folder)")


def config_from_args(args: argparse.Namespace) -> FirmwareConfig:
    """FirmwareConfig from :func:`add_arguments`' options; ConfigError (one line) for a malformed one."""
    params: dict[str, float] = {}
    for item in args.param:
        name, sep, value = item.partition("=")
        try:
            params[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise ConfigError(f"--param: expected NAME=NUMBER, got {item!r}")
    home: dict[str, float] = {}
    if args.home:
        parts = args.home.split(",")
        try:
            values = [float(x) for x in parts]
        except ValueError:
            values = []
        if len(values) not in (3, 4):
            raise ConfigError(f"--home: expected LAT,LON,ALT[,YAW_DEG], got {args.home!r}")
        home = {"home_lat_deg": values[0], "home_lon_deg": values[1], "home_alt_m": values[2],
                "home_yaw": math.radians(values[3]) if len(values) == 4 else 0.0}
    return FirmwareConfig(binary=args.sitl, instance=args.instance, sysid=args.sysid, speedup=args.speedup,
                          params=params, udp_port=args.udp_port, run_dir=args.run_dir, **home)


def ready_line(fw: Firmware) -> str:
    """The vehicle process's READY line, in ``rephoto.sim.serve.ReadyInfo``'s format (no camera, no truth)."""
    return f"READY mavlink={fw.url} connect={fw.url} camera=none stream=none truth=none"


def serve(config: FirmwareConfig, stop: threading.Event, ready: Callable[[str], None] | None = None) -> int:
    """Run the firmware until ``stop`` is set; ``ready(line)`` once it listens. Returns its exit code;
    FirmwareError when it exits by itself."""
    with running_firmware(config) as fw:
        if ready is not None:
            ready(ready_line(fw))
        while not stop.wait(0.2):
            if not fw.running:
                raise FirmwareError(f"{fw.version} exited by itself ({fw.proc.returncode}): "
                                    f"{fw.log_tail() or 'no output'}")
        return fw.stop()


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rephoto.sim.firmware",
                                description="ArduPilot Copter SITL as a rephoto vehicle process")
    add_arguments(p)
    args = p.parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        config = config_from_args(args)
        serve(config, stop, lambda line: print(line, flush=True))
    except RephotoError as e:
        sys.stderr.write(f"rephoto: error: {e}\n")
        return 2
    return 0


@contextlib.contextmanager
def running_firmware(config: FirmwareConfig | None = None) -> Iterator[Firmware]:
    """``with running_firmware(cfg) as fw:`` — always stopped on exit."""
    fw = Firmware.start(config)
    try:
        yield fw
    finally:
        fw.stop()


__all__ = ["DEFAULT_SITL", "ENV_SITL", "Firmware", "FirmwareConfig", "add_arguments", "check_binary",
           "config_from_args", "free_instance", "main", "ready_line", "resolve_binary", "running_firmware", "serve"]


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    sys.exit(main())
