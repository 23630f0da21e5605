"""Importing rephoto is silent and offline: no warning, no socket, no GL context, no pymavlink env."""

import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent(
    """
    import os, pkgutil, socket, importlib, warnings
    warnings.simplefilter("error")

    def refuse(*args, **kwargs):
        raise RuntimeError(f"network access at import: {args}")

    socket.socket.connect = refuse
    socket.create_connection = refuse
    socket.getaddrinfo = refuse

    import rephoto
    names = [m.name for m in pkgutil.walk_packages(rephoto.__path__, "rephoto.")]
    for name in names:
        if name.endswith("__main__"):
            continue
        importlib.import_module(name)
    assert "MAVLINK20" not in os.environ, "pymavlink environment set at import"
    print(len(names))
    """
)


def test_import_every_module_in_fresh_interpreter_without_warnings_or_network():
    out = subprocess.run(
        [sys.executable, "-W", "error", "-c", SCRIPT], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert int(out.stdout.strip().splitlines()[-1]) >= 5
    assert out.stderr.strip() == ""
