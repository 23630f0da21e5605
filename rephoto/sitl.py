"""Where the flight firmware (ArduCopter SITL) is found: ``$REPHOTO_ARDUPILOT_SITL``, else beside the repository
in ``../shared/tools/ardupilot``. ``rephoto.sim.firmware`` runs it; ``rephoto config show`` says which one
(the pipeline never imports the simulator, so both read it from here)."""

from __future__ import annotations

from pathlib import Path

ENV_SITL = "REPHOTO_ARDUPILOT_SITL"
DEFAULT_SITL = Path(__file__).resolve().parents[1].parent / "shared" / "tools" / "ardupilot" / "arducopter"

__all__ = ["DEFAULT_SITL", "ENV_SITL"]
