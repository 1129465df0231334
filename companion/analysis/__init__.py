"""Offline tools on flight logs: replay (the live service's own processing, on a log's raw frames),
review and its charts, scoring against a SITL truth, and calibration of the airframe."""
