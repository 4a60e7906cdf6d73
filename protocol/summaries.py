"""What each core method does, in one line, and the core topics: plain data, shared by the message registry
(tether.protocol.messages.METHODS) and tetherctl's help, which must not load the message models to print it."""

SUMMARIES: dict[str, str] = {
    "ping": "answer at once (latency check)",
    "status": "state, job progress, loop timing, axes, transports",
    "load": "load a program; the machine becomes ready",
    "start": "run the loaded job from its start",
    "pause": "decelerate along the path and hold",
    "resume": "continue forward from where the job stopped (paused, reversing, or ready after a fault and clear, "
              "or after a crash: from its journal)",
    "reverse": "retrace the executed path backwards",
    "stop": "decelerate and end the job",
    "estop": "stop at once; latched until clear",
    "clear": "leave fault or estop",
    "set": "change a live value (speed_factor, settings fields)",
    "settings.get": "the settings in force",
    "reload": "re-read the settings file",
    "subscribe": "receive topic samples as notifications",
    "unsubscribe": "end a subscription",
    "schema": "JSON Schema of every message",
    "calibrate.tension": "cable printer calibration: hold every cable at a tension (torque mode), from idle or ready",
    "calibrate.release": "end calibration's torque mode: position control where the encoders are",
    "calibrate.sample": "wait until the tensioned cables' encoders are still; their averaged readings",
}

TOPICS = ("status", "setpoints", "feedback")
