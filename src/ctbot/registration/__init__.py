"""ctbot.registration."""
