"""rephoto's exceptions, all of them: every user-facing failure is a RephotoError subclass defined here
(the modules that raise them import them from here and keep their names importable)."""

from __future__ import annotations

from collections.abc import Sequence


class RephotoError(Exception):
    """Base class: a failure the user can act on. The CLI prints it on one line and exits 2."""


class ConfigError(RephotoError):
    """A bad name, value or option given by the user (unknown site, malformed pose, ...)."""


class InputFileError(RephotoError):
    """A file that is missing, unreadable or malformed. The message names the file."""


class RenderError(RephotoError):
    """The headless renderer could not start or draw."""


class LinkError(RephotoError):
    """The MAVLink link failed: no heartbeat, no answer, a refused command."""


class LinkTimeout(LinkError):
    """A bounded wait on the vehicle ran out."""


class CommandRejected(LinkError):
    """The vehicle answered a command with a result other than MAV_RESULT_ACCEPTED."""


class CameraError(RephotoError):
    """The camera stream or still download failed."""


class LocalizationFailed(RephotoError):
    """An image could not be localized with enough confidence."""


def check_fields(config: object, checks: dict[str, bool], how: str = "is out of range") -> None:
    """ConfigError naming the first field of ``config`` whose check is False, with its value."""
    for name, ok in checks.items():
        if not ok:
            raise ConfigError(f"{type(config).__name__}.{name} {how}: {getattr(config, name)!r}")


class FirmwareError(RephotoError):
    """The flight firmware (ArduPilot SITL) cannot run: a missing or wrong binary, a port taken, an early exit."""


class VehicleNotReady(LinkTimeout):
    """The vehicle did not become ready to arm (EKF, pre-arm checks) in time; the message carries its reasons."""


class ModeChanged(LinkError):
    """The vehicle changed flight mode on its own (failsafe, fence, pilot): the wait in progress ended."""


class UnknownParameter(CommandRejected):
    """The vehicle has no parameter of that name (it never echoed a PARAM_VALUE for it)."""


class FenceRejected(CommandRejected):
    """The vehicle refused the geofence: its MISSION_ACK carried an error, or it did not take a FENCE_* parameter."""


# ---- raised by rephoto.mission --------------------------------------------------------------------


class MissionError(ConfigError):
    """A mission file that does not validate: one ``file:line: field: message`` per problem, in ``errors``
    (sorted by line) and joined by newlines in the message."""

    def __init__(self, errors: str | Sequence[str]) -> None:
        self.errors = (errors,) if isinstance(errors, str) else tuple(errors)
        super().__init__("\n".join(self.errors))


# ---- raised by rephoto.fleet ----------------------------------------------------------------------


class FleetError(MissionError):
    """A fleet file that does not validate: one ``file:line: field: message`` per problem."""


# ---- raised by rephoto.patrol ---------------------------------------------------------------------


class PatrolBusy(ConfigError):
    """Another patrol holds the drone."""


class PreflightError(RephotoError):
    """The drone or its camera did not answer before take-off: nothing flew."""


class TargetNotStarted(RephotoError):
    """A transient link error before anything of this target moved: nothing of it flew, safe to retry."""


# ---- raised by rephoto.archive --------------------------------------------------------------------


class ArchiveWriteError(RephotoError):
    """A write to the archive failed (disk full, file too large, I/O error); entries archived earlier
    are untouched and the half-written one was removed."""


# ---- raised by rephoto.reanalyse ------------------------------------------------------------------


class SchedulerUnreachable(RephotoError):
    """The Dask scheduler at the given address did not answer: nothing started."""


# ---- raised by rephoto.drone.limits ---------------------------------------------------------------


class FenceViolation(RephotoError):
    """A position setpoint outside the geofence, refused."""


# ---- raised by rephoto.stage1.mapping -------------------------------------------------------------


class MapQualityError(RephotoError):
    """The reconstruction failed the quality gate."""


class MapNeedsRebuild(MapQualityError):
    """Too few new images registered into the existing map: the site changed too much."""


# ---- raised by rephoto.stage1.calibrate_flight ----------------------------------------------------


class CalibrationShotFailed(LocalizationFailed):
    """A calibration shot that did not localize, with what to do about it."""


# ---- raised by rephoto.stage1.calibration_plan ----------------------------------------------------


class NoCalibrationSpot(ConfigError):
    """The map offers no spot with room and coverage for the calibration's moves."""


# ---- raised by rephoto.stage1.localize_worker -----------------------------------------------------


class LocalizerWorkerError(RephotoError):
    """The localizer worker process died or could not start."""


class LocalizationTimeout(LocalizationFailed):
    """One localization ran past ``call_timeout_s``: that image failed; the worker was replaced."""


class LocalizerWorkerDied(LocalizerWorkerError, LocalizationFailed):
    """The worker died during one localization: that image failed; a fresh worker serves the next call."""


# ---- raised by rephoto.stage2.methods -------------------------------------------------------------


class AlignmentFailed(RephotoError):
    """No usable correspondence between the target and the current image (e.g. too few matches)."""


# ---- raised by rephoto.stage2.kadfp.checkpoint ----------------------------------------------------


class CheckpointError(InputFileError):
    """A KADFP checkpoint is missing, corrupt, or does not fit the requested model config."""


# ---- raised by flows.postgres ---------------------------------------------------------------------


class DatabaseError(RephotoError):
    """The fleet's database cannot be used: one line saying why."""
