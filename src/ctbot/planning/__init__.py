"""ctbot.planning."""
