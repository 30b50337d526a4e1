"""The fleet link: Zenoh and in-memory transports, the wire codec and keys, inbox validation and
receiver-side fault injection, the mission clock and per-process records. Imports only the pure
core below it."""
