"""tetherd: the motion-control service (loop, state machine, safety, transports, socket server)."""
