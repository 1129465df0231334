"""The MAVLink side of the service: transports, framing, validation. Nothing here knows the filter."""
