"""sessions layer (see DESIGN.md)."""
