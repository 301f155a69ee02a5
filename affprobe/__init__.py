"""Shared core of affprobe: the taxonomy, the UMD layout (reader and synthetic renderer), I/O."""

__version__ = "0.1.0"
