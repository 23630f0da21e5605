"""The roots of rephoto's exceptions. Every user-facing failure is a RephotoError subclass: the kinds here,
and the more specific ones modules define on them (``MissionError``, ``FleetError``, ``PatrolBusy``, …)."""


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
