"""pacekeeper: command line, mission files and run output shared by every runner."""

__version__ = "0.1.0"
