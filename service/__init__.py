"""Online stage: the asyncio streaming server and the ``facestream`` CLI.

This package owns all of the online IO: serial, UDP and OSC sources, replay
of recorded logs, the OSC, recorder, LSL and renderer sinks, and the command
line. It composes ``protocol`` (pure wire formats), ``calibration`` (the
model file, loaded without scipy) and ``renderer`` (in a thread of its own).
Blocking work never runs on the event loop.
"""

if not __name__.startswith("facestream."):
    # The folder sits at the top of the repository, but the package is
    # installed as facestream.service: a bare "import service" (from a source
    # checkout on sys.path) would load a second copy under a generic name.
    raise ImportError(f"import facestream.service, not {__name__}")
