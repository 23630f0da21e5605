"""rephoto: precise drone rephotography by vision alone."""

__version__ = "0.1.0"
