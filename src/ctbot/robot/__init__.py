"""ctbot.robot."""
