"""haul web."""
