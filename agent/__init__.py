"""Agent: the companion computer of one or more vehicles. Each tick it runs the law
(``coordination.agent_core``) for its vehicles, drives their autopilots over MAVLink 2 and
publishes their states on the fleet link (docs/architecture.md)."""
