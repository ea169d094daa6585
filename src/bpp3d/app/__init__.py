"""Web viewer and the human-vs-AI packing game (section 5.6)."""
