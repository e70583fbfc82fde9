"""The paired compositional benchmark: every method replays the same stored initial states."""
