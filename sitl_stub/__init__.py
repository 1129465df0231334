"""sitl_stub: the bundled SITL. It builds its vehicle on companion.model (one physics model) and
flies the paper's scenarios; the MAVLink front end sits on top of this library."""
