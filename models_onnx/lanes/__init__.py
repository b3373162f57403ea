"""The lane-marking SegNet: a procedural road renderer with exact masks, training and export."""
