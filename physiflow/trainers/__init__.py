"""Training loops of the four stages."""
