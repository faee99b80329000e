"""flexinv.plant_sim."""
