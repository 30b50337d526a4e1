"""pacekeeper, the top layer: the command line (``cli``), mission files (``missionfile``), process
orchestration (``deploy``) and run output (``report``). Nothing below imports it; see
docs/architecture.md."""

__version__ = "0.1.0"
