"""Transports: the adapters between setpoints in axis units and a device's wire protocol."""
