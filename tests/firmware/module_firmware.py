"""One ArduCopter SITL process for a whole test module, in its own run folder, stopped cleanly at the end."""

from collections.abc import Iterator

from rephoto.sim.firmware import Firmware, FirmwareConfig


def module_firmware(tmp_path_factory, instance: int, speedup: float) -> Iterator[Firmware]:
    """For a module-scoped fixture: ``yield from module_firmware(tmp_path_factory, I, SPEEDUP)``."""
    cfg = FirmwareConfig(speedup=speedup, instance=instance, run_dir=str(tmp_path_factory.mktemp("sitl")), udp_port=0)
    f = Firmware.start(cfg)
    try:
        yield f
    finally:
        code = f.stop()
        assert code in (0, -15), f"firmware exit {code}: {f.log_tail()}"
