"""The embedded default world: sites, lighting, scene changes, renderer, vehicle and camera."""
