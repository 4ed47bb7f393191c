"""Small stages for testing the engine without the photogrammetry."""
