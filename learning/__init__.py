"""haul learning."""
