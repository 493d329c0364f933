"""haul datagen."""
