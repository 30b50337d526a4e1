"""The MAVLink layer, shared by both sides of the autopilot wire (the agent's vehicle client and
the simulated vehicle, the ground station's traffic sensing and the obstacle's traffic): UDP
endpoints and pymavlink codec helpers. Imports only pymavlink and the pure core."""
