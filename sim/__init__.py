"""The batched single-process mission simulator (``simulator``; its compiled loops, ``kernels``):
the same laws as the networked fleet, every run of a batch advanced at once, for speed and as
the reference the networked runs are compared with. The networked run's simulated world (its
vehicles, the obstacle, ADS-B) is ``world``."""
