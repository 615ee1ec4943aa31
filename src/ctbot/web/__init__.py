"""ctbot.web."""
