"""Motion planners: each turns commands and time into joint-space setpoints."""
