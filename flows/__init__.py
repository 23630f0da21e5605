"""Prefect flows over the rephoto library: ``update_map``, ``patrol`` and ``report`` (see prefect.yaml)."""
