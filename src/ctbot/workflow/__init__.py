"""ctbot.workflow."""
