"""Simulated devices: the machine without hardware."""
