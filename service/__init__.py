"""Online stage: the asyncio streaming server and the ``facestream`` CLI.

This package owns all of the online IO: serial, UDP and OSC sources, replay
of recorded logs, the OSC, recorder, LSL and renderer sinks, and the command
line. It composes ``protocol`` (pure wire formats), ``calibration`` (the
model file, loaded without scipy) and ``renderer`` (in a thread of its own).
Blocking work never runs on the event loop.
"""
