"""The synthetic SOTIF world (renderer, labels) and the built-in ensemble recipe."""
