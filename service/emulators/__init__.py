"""Devices played from a recorded session, for rehearsals and tests (``facestream emulate``)."""
