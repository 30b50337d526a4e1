"""Ground station: the virtual leader's shell. It reads a tick (the agents' states, each vehicle's
own telemetry, the obstacle sensor, who is alive), lets the pure ``coordination.station_core``
decide, and acts: publishes the pace, the estimate, proxies and the safe state, sends MAVLink
holds, records (docs/architecture.md)."""
