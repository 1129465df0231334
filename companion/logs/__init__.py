"""The service's log format, MCAP: the channels, the writer and the logbook that rotates files behind a
queue, the readers (every message, or one topic fast), recovery of a file cut short, and ``log info``.
Nothing here knows the estimator or MAVLink: frames are bytes, records are JSON."""
