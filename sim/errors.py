"""The simulator's own errors, importable without loading the simulator (the command line
catches them before any run)."""


class BatchError(ValueError):
    """Runs that cannot share a batch, or a kernel that cannot run here."""
