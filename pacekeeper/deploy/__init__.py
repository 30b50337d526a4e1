"""Running a mission as processes: the local launcher (``run``), the docker-compose deployment
and its container faults."""
