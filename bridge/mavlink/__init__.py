"""The MAVLink boundary: encoding setpoints and mocap, decoding telemetry. The only Python
code of the bridge that imports pymavlink or knows NED (docs/conventions.md), apart from
the flight-log reader it serves."""
