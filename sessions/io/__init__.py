"""Files in and out: lever references, telemetry MCAP, Rerun output, atomic writes."""
