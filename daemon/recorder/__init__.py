"""The flight recorder (MCAP files of every job and of the recent past) and the live Foxglove connection."""

from tether.daemon.recorder.recorder import Recorder

__all__ = ["Recorder"]
