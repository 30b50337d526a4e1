"""The run's records and the run directory's layout: what each process writes (its CSV records, a
vehicle's truth, an agent's tick rows, their incarnations) and where, for the processes that
write them and the merge that reads them. Imports nothing of the project's but the pure core's
types; no clock, no link."""
