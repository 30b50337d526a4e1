"""Ground station: the virtual leader (networked runner, see DESIGN.md)."""
