"""The simulated inspection sites, by name: ``indoor``, ``yard`` and ``campus``.

Each site module has a ``build() -> Site``; ``get_site`` builds a site once and caches it.
"""

from __future__ import annotations

import importlib
from functools import cache

from rephoto.errors import ConfigError
from rephoto.sim.scene import Site

_MODULES = {"campus": "campus", "indoor": "indoor", "yard": "yard"}


def site_names() -> list[str]:
    """The known site names, sorted."""
    return sorted(_MODULES)


@cache
def get_site(name: str) -> Site:
    """The site called ``name`` (built on first use, then cached)."""
    if name not in _MODULES:
        raise ConfigError(f"unknown site {name!r}; known: {', '.join(site_names())}")
    module = importlib.import_module(f"rephoto.sim.sites.{_MODULES[name]}")
    return module.build()
