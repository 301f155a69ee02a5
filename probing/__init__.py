"""Probing half: extract layer-wise states from a VLA, train probes, sweep layers, report."""
