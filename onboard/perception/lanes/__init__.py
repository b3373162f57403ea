"""Lane detection: the RANSAC and SegNet methods behind one interface (see types.py)."""
