"""ctbot.net."""
