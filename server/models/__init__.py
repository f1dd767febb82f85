"""Physical models: one model per module (material properties, heat conduction)."""
