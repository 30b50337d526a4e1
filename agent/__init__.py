"""Agent: the companion computer of one vehicle (networked runner, see DESIGN.md)."""
