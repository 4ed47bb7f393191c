"""Layer 0: what every layer shares: the error types, the JSON/CSV readers and writers, image reading."""
